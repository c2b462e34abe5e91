"""``fdf-fmu campaign [FILE] [--runs N] [--scheduler ADDRESS] [--out DIR] [--fmu-sample K]``.

Runs (or resumes) a campaign on dask, re-flies a sample through the FMUs, searches the
worst case and writes the report into the output folder.  A resume reuses every chunk,
the FMU check, the worst-case search and the report already in the folder for the same
campaign fingerprint (campaign, model and detector file contents, version), and refuses
a folder holding results made with other inputs.

Exit status: 0 done; 2 invalid input or an unusable output folder (one line on stderr).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

__all__ = ["add_parser", "run", "main"]


def _plain(text: str) -> str:
    """Docstring text for a terminal: no RST literals or roles."""
    import re
    return re.sub(r":\w+:`~?([^`]+)`", r"\1", text).replace("``", "")


def _configure(p: argparse.ArgumentParser):
    p.add_argument("file", nargs="?", default=None,
                   help="campaign file (.toml or .json); default: the packaged default campaign")
    p.add_argument("--runs", type=int, default=None,
                   help="scale the campaign to N flights (split over its groups in proportion, "
                        "each group's grid stratified; warns about grid values left without "
                        "a run); the worst-case search is scaled with it")
    p.add_argument("--scheduler", default=None,
                   help="address of an existing dask scheduler (tcp://host:port); default: a "
                        "local cluster")
    p.add_argument("--workers", type=int, default=2, help="worker processes of the local cluster")
    p.add_argument("--out", default=None,
                   help="output folder (default: campaign-<name>); an existing one is resumed")
    p.add_argument("--fmu-sample", type=int, default=None, metavar="K",
                   help="re-fly K runs through the FMUs to check the batch engine (default: the "
                        "campaign file's fmu_sample)")
    p.add_argument("--chunk-size", type=int, default=None, help="runs per dask task")
    p.add_argument("--no-worst-case", action="store_true",
                   help="skip the worst-case search (default: run it, or reuse the folder's)")
    p.add_argument("--no-report", action="store_true",
                   help="skip the report (and the verdict lines printed from it)")
    p.add_argument("--quiet", action="store_true",
                   help="no progress bars or progress messages; the verdict lines and the "
                        "report path are still printed")
    return p


class _LazyClient:
    """A dask client opened on first use: resuming a finished campaign (every chunk and
    check on disk) then starts no cluster at all."""

    def __init__(self, scheduler, workers):
        self._args = (scheduler, workers)
        self._client = self._cluster = None

    def _get(self):
        if self._client is None:
            from .engine import open_client
            self._client, self._cluster = open_client(*self._args)
        return self._client

    def __getattr__(self, name):
        return getattr(self._get(), name)

    def close(self):
        if self._client is not None:
            self._client.close()
            if self._cluster is not None:
                self._cluster.close()


def _cached(path: Path, key: dict, compute, log):
    """The result stored in ``path`` when it was computed for ``key`` (the campaign's
    fingerprint and the settings of the step), else ``compute()`` stored with the key."""
    try:
        stored = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        stored = None
    if isinstance(stored, dict) and stored.get("cache_key") == key and "result" in stored:
        log(f"{path.name}: reused (same campaign fingerprint)")
        return stored["result"]
    result = compute()
    path.write_text(json.dumps({"cache_key": key, "result": result}, indent=2, default=str) + "\n",
                    encoding="utf-8")
    return json.loads(json.dumps(result, default=str))  # what a resume will read back


def _reusable_report(out: Path, key: dict):
    """The headline of the report in ``out`` if it was written for ``key``, else None."""
    try:
        stored = json.loads((out / "report_key.json").read_text(encoding="utf-8"))
        head = json.loads((out / "headline.json").read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    if stored != json.loads(json.dumps(key, default=str)) or not (out / "report.html").is_file():
        return None
    return head


def add_parser(subparsers):
    """Register the ``campaign`` sub-command on an argparse sub-parser set."""
    p = subparsers.add_parser("campaign", help="Monte-Carlo evaluation campaign on dask",
                              description=_plain(__doc__),
                              formatter_class=argparse.RawDescriptionHelpFormatter)
    _configure(p)
    p.set_defaults(func=run)
    return p


@dataclass(frozen=True)
class _Console:
    """Where the command writes: ``say`` always (verdicts, report path, errors),
    ``log`` for progress chatter (silent under --quiet)."""

    say: Callable
    log: Callable


@dataclass(frozen=True)
class _Cached:
    """A step's result as stored in (or read back from) its cache file, and the key it
    was stored under; both None for a step that was not run."""

    result: dict | None
    key: dict | None


@dataclass(frozen=True)
class _Checks:
    """The stored results of a campaign and the checks made on them."""

    info: dict
    runs: object  # the runs table (pandas DataFrame)
    fmu: _Cached
    worst: _Cached


def _console(args) -> _Console:
    # --quiet drops the progress bars and the chatter, never the verdicts or the report path
    say = lambda *a: print(*a, file=sys.stderr)  # noqa: E731
    log = (lambda *a, **k: None) if getattr(args, "quiet", False) else say
    return _Console(say=say, log=log)


def _scaled(campaign, runs: int):
    """``campaign.with_runs(runs)``, each of its warnings raised once more where Python's
    filters would hide a repeat (the command line prints each as one line)."""
    import warnings

    from .config import CampaignWarning
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", CampaignWarning)
        campaign = campaign.with_runs(runs)
    for w in caught:
        warnings.warn_explicit(w.message, w.category, w.filename, w.lineno)
    return campaign


def _with_chunk_size(campaign, chunk_size: int):
    """The campaign with ``--chunk-size`` (checked, and the campaign's size re-checked)."""
    from dataclasses import replace

    from .config import CampaignError, check_campaign_size
    from .engine import campaign_detector
    if chunk_size < 1:
        raise CampaignError(f"--chunk-size must be >= 1, got {chunk_size}")
    campaign = replace(campaign, chunk_size=chunk_size,
                       raw={**campaign.raw, "chunk_size": chunk_size})
    check_campaign_size(campaign.groups, campaign.chunk_size,
                        campaign_detector(campaign).model, campaign.source)
    return campaign


def _campaign_of(args):
    """The campaign of the command line: the file, scaled by --runs, with --chunk-size."""
    from .config import CampaignError, load_campaign
    if args.workers < 1:  # a local cluster without a worker waits for ever
        raise CampaignError(f"--workers must be >= 1, got {args.workers}")
    campaign = load_campaign(args.file)
    if args.runs is not None:
        campaign = _scaled(campaign, args.runs)
    if args.chunk_size is not None:
        campaign = _with_chunk_size(campaign, args.chunk_size)
    return campaign


def _fmu_sample(campaign, args) -> int:
    """Runs to re-fly through the FMUs: --fmu-sample, else the campaign file's."""
    from .config import CampaignError
    k = campaign.fmu_sample if args.fmu_sample is None else args.fmu_sample
    if k < 0:
        raise CampaignError(f"--fmu-sample must be >= 0, got {k}")
    return k


def _announce(campaign, out: Path, log) -> None:
    """The campaign's size, output folder and detector settings."""
    from ..detector import settings_line
    from .engine import campaign_detector
    log(f"campaign {campaign.name}: {campaign.runs} flights × {len(campaign.thresholds)} threshold "
        f"modes → {out}")
    log(settings_line(campaign_detector(campaign))
        + (f"; campaign overrides {campaign.settings}" if campaign.settings else ""))


def _fmu_check(campaign, k: int, out: Path, log) -> _Cached:
    """The batch-engine-vs-FMU check of ``k`` runs, cached in ``fmu_check.json``."""
    from .engine import fmu_agreement
    key = {"fingerprint": campaign.fingerprint(), "fmu_sample": k}
    return _Cached(_cached(out / "fmu_check.json", key, lambda: fmu_agreement(campaign, k, log=log), log),
                   key)


def _worst_case(campaign, client, df, out: Path, args, log) -> _Cached:
    """The worst-case search, cached in ``worst_case.json`` (nothing when disabled)."""
    if not (campaign.worst_case.get("enabled", True) and not args.no_worst_case):
        return _Cached(None, None)
    from .worst_case import worst_case_search

    def search():
        tw = time.perf_counter()
        w = worst_case_search(campaign, client, log=log, runs=df, progress=not args.quiet)
        w["seconds"] = time.perf_counter() - tw
        return w
    key = {"fingerprint": campaign.fingerprint(),
           "worst_case": json.loads(json.dumps(campaign.worst_case, default=str))}
    return _Cached(_cached(out / "worst_case.json", key, search, log), key)


def _run_and_check(campaign, k: int, out: Path, args, log) -> _Checks | None:
    """Run (or resume) the batch stages, then the FMU check and the worst-case search;
    None (and one line on stderr) when ``out`` is not usable for this campaign."""
    from .engine import CampaignOutputError, load_runs, run_campaign
    client = _LazyClient(args.scheduler, args.workers)  # a finished campaign needs no cluster
    try:
        try:
            info = run_campaign(campaign, out, client=client, progress=not args.quiet, log=log)
        except CampaignOutputError as exc:
            print(f"fdf-fmu campaign: error: {exc}", file=sys.stderr)
            return None
        df = load_runs(out)
        fmu = _fmu_check(campaign, k, out, log)
        worst = _worst_case(campaign, client, df, out, args, log)
    finally:
        client.close()
    return _Checks(info=info, runs=df, fmu=fmu, worst=worst)


def _report_head(campaign, checks: _Checks, out: Path, log) -> dict:
    """The report's headline: the report in ``out`` when nothing it shows changed,
    else a new report (and its key) written."""
    from .engine import campaign_detector
    info = checks.info
    # a report made from the same results and checks is reused: nothing it shows changed
    computed = sum(st.get("computed", 0) for st in info.get("stages", {}).values())
    report_key = {"fingerprint": campaign.fingerprint(), "fmu": checks.fmu.key,
                  "worst": checks.worst.key if checks.worst.result is not None else None}
    head = _reusable_report(out, report_key) if computed == 0 else None
    if head is None:
        from .report import write_report
        surfaces = list(campaign_detector(campaign).bank.surfaces)
        ops = info.get("operating_points")
        head = write_report(out, checks.runs, campaign, surfaces, info=info, fmu=checks.fmu.result,
                            worst=checks.worst.result, ops=ops)
        (out / "report_key.json").write_text(json.dumps(report_key, default=str) + "\n",
                                             encoding="utf-8")
    else:
        log("report: reused (same results and checks)")
    return head


#: Bin edges of Z for the verdict line when a campaign draws Z from a range.
_VERDICT_Z_EDGES = (0.0, 0.05, 0.1, 0.2, 0.3, 0.5, 1.0)


def _missed_text(missed_by_degree: dict) -> str:
    """``Z=0.2: 1/40, …`` per flown degree; binned (``Z in [0.2, 0.3): …``) when there
    are more distinct degrees than bins (degrees drawn from a range), so the line stays
    one line."""
    items = sorted((float(z), v["missed"], v["excited"]) for z, v in missed_by_degree.items())
    if len(items) <= len(_VERDICT_Z_EDGES):
        return ", ".join(f"Z={z:g}: {m}/{n}" for z, m, n in items)
    parts = []
    for lo, hi in zip(_VERDICT_Z_EDGES, _VERDICT_Z_EDGES[1:]):
        last = hi == _VERDICT_Z_EDGES[-1]
        inside = [(m, n) for z, m, n in items if lo <= z and (z < hi or (last and z <= hi))]
        if inside:
            parts.append(f"Z in [{lo:g}, {hi:g}{']' if last else ')'}: "
                         f"{sum(m for m, _ in inside)}/{sum(n for _, n in inside)}")
    return ", ".join(parts)


def _say_verdicts(head: dict, out: Path, say) -> None:
    """One verdict line per threshold mode, then the report's path."""
    for mode, h in head["modes"].items():
        say(f"{mode}: false alarms {h['false_alarms']}/{h['fault_free_runs']} fault-free runs; "
            f"missed (excited) {_missed_text(h['missed_by_degree'])}"
            f"; numerical failures {h['numerical_failures_all_levels']}/"
            f"{h['runs_all_levels']}")
    say(f"report: {out / 'report.html'}")


def run(args) -> int:
    """Run the ``campaign`` command; returns the exit status (0 ok, 2 invalid input).

    Parameters
    ----------
    args : argparse.Namespace
        The options of :func:`add_parser` (file, runs, scheduler, workers, out,
        fmu_sample, chunk_size, no_worst_case, no_report, quiet).

    Returns
    -------
    int
        0 when done; 2 for an invalid campaign or option, or an unusable output folder
        (one line on stderr).
    """
    from .config import CampaignError

    console = _console(args)
    try:
        campaign = _campaign_of(args)
        k = _fmu_sample(campaign, args)
    except CampaignError as exc:
        print(f"fdf-fmu campaign: error: {exc}", file=sys.stderr)
        return 2
    out = Path(args.out or f"campaign-{campaign.name}")
    _announce(campaign, out, console.log)
    t0 = time.perf_counter()
    checks = _run_and_check(campaign, k, out, args, console.log)
    if checks is None:
        return 2
    info = checks.info
    info["total_seconds"] = time.perf_counter() - t0
    (out / "run_info.json").write_text(json.dumps(info, indent=2, default=str) + "\n", encoding="utf-8")
    if not args.no_report:
        _say_verdicts(_report_head(campaign, checks, out, console.log), out, console.say)
    console.log(f"done in {info['total_seconds']:.1f} s ({info['wall_seconds']:.1f} s batch stages)")
    return 0


def main(argv=None) -> int:
    """Stand-alone entry point: ``python -m fdf_fmu.campaign.cli [FILE] [options]``;
    a user error is one line on stderr and exit code 2, as in ``fdf-fmu campaign``."""
    import os

    from ..errors import FdfError
    p = _configure(argparse.ArgumentParser(prog="fdf-fmu campaign", description=_plain(__doc__),
                                           formatter_class=argparse.RawDescriptionHelpFormatter))
    args = p.parse_args(argv)
    try:
        return run(args)
    except (FdfError, OSError) as exc:
        if os.environ.get("FDF_FMU_DEBUG"):
            raise
        print(f"fdf-fmu campaign: error: {' '.join(str(exc).split())}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
