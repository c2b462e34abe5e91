"""How long a new detector's diagnosis windows live: long enough to hold the information.

The diagnosis decides on windows in which it estimates the state and the sensor biases
afresh (``docs/theory.md`` §13).  On a fast airframe a 2 s window holds plenty of a
surface's damage; on a slow one (a transport's lateral modes near 1 rad/s) the state's
free response absorbs most of it, and a 2 s window misses faults that a longer one sees.
So a new detector's window is chosen from the information of the model's own flights:

* for each surface and each of the model's generated pulse manoeuvres (a doublet and a
  3-2-1-1 on every surface, timed from the model's modes and scaled to its envelope:
  :func:`~fdf_fmu.manoeuvres.model_manoeuvre`), the Cramér-Rao bound of a single fault's
  degree in the best window of the flight (:func:`~fdf_fmu.flight.information.
  best_window_information`: the state and the sensor biases unknown, the calibration's
  model uncertainty as a prior, the documented sensor noise);
* the window is the shortest of :data:`WINDOW_LADDER` in which every surface's damage of
  ``degree`` stands ``snr`` bound standard deviations clear on the manoeuvre that shows
  it best; its windows start every ``window / WINDOWS_PER_LIFE``.

The shortest rung is the packaged detectors' 2 s window.  Where no rung is long enough
(the information saturates: the manoeuvres are too weak for the noise and the model
uncertainty), the window is the shortest that holds :data:`NEARLY_ALL` of what the
longest gives the weakest surface, and the choice says which surfaces fall short.

Pulse manoeuvres, not a multisine: a pulse's information does not depend on how long the
flight is, a multisine's does (its harmonics are those of the flight's length), and the
window must not change with the calibration's ``duration`` (but for the rungs that do not
fit its flights, which are not tried, and the choice says so).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["ALIKE_SHARE", "PULSE_MANOEUVRES", "WINDOW_LADDER", "WINDOWS_PER_LIFE", "WindowChoice",
           "choose_diagnosis_window", "format_window_choice"]

#: The manoeuvres the information is measured on (generated from any model).
PULSE_MANOEUVRES = ("doublet", "3211")

#: The diagnosis window lengths a new detector chooses from (s).
WINDOW_LADDER = (2.0, 3.0, 4.0, 6.0, 8.0)

#: Windows alive at once (the packaged 2 s windows start every 0.1 s).
WINDOWS_PER_LIFE = 20

#: The damage degree each surface's window must show, and by how many bound standard
#: deviations: the issue's isolation level, at an evidence ``snr²`` about twice a calibrated
#: decision threshold with its penalty.
DEGREE = 0.2
SNR = 8.0

#: A pair is moved alike when knowing the other may be damaged leaves a surface less
#: than this share of its SNR alone (and less than ``SNR``).
ALIKE_SHARE = 0.5

#: Where no rung reaches ``SNR``, the window is the shortest that gives the weakest surface
#: this share of the longest rung's SNR: a longer one would add model error, not evidence.
NEARLY_ALL = 0.9


@dataclass(frozen=True, eq=False)
class WindowChoice:
    """A diagnosis window chosen from the information of a model's flights.

    Attributes
    ----------
    window, spacing : float
        The chosen ``diagnosis_window`` and ``diagnosis_window_spacing`` (s).
    reached : bool
        Whether every surface reaches ``snr`` in ``window`` (False: no rung does, and
        faults of ``degree`` on the surfaces short of it may be missed).
    degree, snr : float
        The requirement.
    ladder : tuple of float
        The windows tried (s).
    surfaces, manoeuvres : tuple of str
        Rows and columns of ``degree_snr``.
    degree_snr : ndarray, (len(ladder), q, m)
        ``degree / bound std`` of each surface's single fault, in the best window of each
        manoeuvre, per rung.
    apart_snr : ndarray, (q, q)
        In the chosen window, on the manoeuvre that shows it best: ``[i, j]`` the SNR of
        ``i``'s damage once ``j``'s degree is unknown too (the diagonal: ``i`` alone).  A
        pair below ``snr`` is moved alike by these manoeuvres, and a fault on either may
        end ambiguous between them.
    """

    window: float
    spacing: float
    reached: bool
    degree: float
    snr: float
    ladder: tuple
    surfaces: tuple
    manoeuvres: tuple
    degree_snr: np.ndarray
    apart_snr: np.ndarray

    def best_snr(self) -> np.ndarray:
        """(len(ladder), q): each surface's SNR on the manoeuvre that shows it best."""
        return self.degree_snr.max(axis=2)

    def to_dict(self) -> dict:
        """A JSON-ready record (the detector's calibration record keeps it)."""
        return {"method": "fdf_fmu.diagnosis_window.choose_diagnosis_window",
                "window": self.window, "spacing": self.spacing, "reached": self.reached,
                "degree": self.degree, "snr": self.snr, "ladder": list(self.ladder),
                "manoeuvres": list(self.manoeuvres),
                "best_snr": {s: [round(float(v), 3) for v in col]
                             for s, col in zip(self.surfaces, self.best_snr().T)},
                "alike": [[a, b, round(float(min(self.apart_snr[i, j], self.apart_snr[j, i])), 3)]
                          for (i, j) in self.alike_pairs()
                          for a, b in [(self.surfaces[i], self.surfaces[j])]]}

    def alike_pairs(self) -> list:
        """The pairs ``(i, j)`` these manoeuvres move alike: either surface's SNR falls
        below ``snr`` once the other may be damaged too, and below :data:`ALIKE_SHARE` of
        its SNR alone (a weak surface alone is :attr:`reached`'s concern)."""
        A, alone = self.apart_snr, np.diag(self.apart_snr)
        lost = (A < self.snr) & (A < ALIKE_SHARE * alone[:, None])
        return [(i, j) for i in range(len(alone)) for j in range(i + 1, len(alone))
                if lost[i, j] or lost[j, i]]


def choose_diagnosis_window(model, surfaces, noise_std, *, manoeuvres=PULSE_MANOEUVRES,
                            h=0.01, duration=20.0, uncertainty=0.005, degree=DEGREE, snr=SNR,
                            ladder=WINDOW_LADDER) -> WindowChoice:
    """The shortest diagnosis window in which each surface's damage shows clearly.

    Parameters
    ----------
    model : LinearModel
    surfaces : sequence of str
        The bank's surfaces.
    noise_std : (m_y,) array_like
        Sensor noise standard deviation per output (the calibration's).
    manoeuvres : sequence of str
        Manoeuvre names (:func:`~fdf_fmu.manoeuvres.manoeuvre_commands`), flown for
        ``duration`` seconds at step ``h``; default :data:`PULSE_MANOEUVRES`.
    uncertainty : float
        Relative model uncertainty, a prior on the airframe's entries.
    degree, snr : float
        Each surface's damage ``degree`` must be ``snr`` bound standard deviations in one
        window, on at least one manoeuvre.
    ladder : sequence of float
        The windows to try, shortest first (s); those shorter than ``duration``.

    Returns
    -------
    WindowChoice

    Raises
    ------
    ScenarioError
        No manoeuvre, no rung shorter than the flights, or a requirement that is not a
        positive number (named with its value).
    """
    from .errors import ScenarioError
    from .flight.information import best_window_information, window_fits
    from .manoeuvres import manoeuvre_commands
    for name, v in (("degree", degree), ("snr", snr)):
        if isinstance(v, bool) or not (isinstance(v, (int, float)) and np.isfinite(v) and v > 0):
            raise ScenarioError(f"the window requirement {name} must be a positive number, "
                                f"got {v!r}")
    n_samples = max(1, int(round(duration / h)))
    ladder = tuple(float(L) for L in ladder if window_fits(L, h, n_samples))  # that fit
    if not manoeuvres or not ladder or list(ladder) != sorted(ladder):
        raise ScenarioError(f"choosing a diagnosis window needs manoeuvres and a ladder of "
                            f"windows, shortest first; got {list(manoeuvres)!r} and "
                            f"{list(ladder)!r}")
    t = np.arange(n_samples) * h
    commands = [manoeuvre_commands(model, mv, t)[0] for mv in manoeuvres]
    infos = [[best_window_information(model, U, h, surfaces, noise_std, L,
                                      model_uncertainty=uncertainty) for U in commands]
             for L in ladder]
    table = degree * np.sqrt(np.array([[w.information for w in row] for row in infos]))
    table = table.transpose(0, 2, 1)
    best = table.max(axis=2)
    clear = (best >= snr).all(axis=1)
    if clear.any():
        rung = int(np.argmax(clear))
    else:  # the shortest that holds nearly all a longest window gives the weakest surface
        weakest = best.min(axis=1)
        rung = int(np.argmax(weakest >= NEARLY_ALL * weakest[-1]))
    apart = degree * np.sqrt(np.maximum(np.max([w.separated for w in infos[rung]], axis=0), 0))
    return WindowChoice(ladder[rung], ladder[rung] / WINDOWS_PER_LIFE, bool(clear[rung]),
                        float(degree), float(snr), ladder, tuple(surfaces), tuple(manoeuvres),
                        table, apart)


def format_window_choice(record: dict) -> str:
    """A choice's record (:meth:`WindowChoice.to_dict`, as a detector's calibration record
    keeps it) and the table it was made from, for a terminal."""
    r = record
    need = (f"every surface's damage Z = {r['degree']:g} {r['snr']:g} bound std clear on its "
            f"best manoeuvre ({', '.join(r['manoeuvres'])}; state and sensor biases unknown)")
    head = (f"diagnosis window {r['window']:g} s (windows every {r['spacing']:g} s): "
            + (f"the shortest with {need}" if r["reached"] else
               f"no window up to {r['ladder'][-1]:g} s has {need}; the shortest that gives "
               f"the weakest surface {NEARLY_ALL:.0%} of the longest's SNR"))
    dropped = [L for L in WINDOW_LADDER if L not in r["ladder"]]
    if dropped:
        head += (f" (windows of {', '.join(f'{L:g}' for L in dropped)} s were not tried: "
                 "they do not fit the calibration flights, --duration)")
    width = max(len(s) for s in r["best_snr"])
    lines = [head, f"  {'SNR of Z':{width}s}  " + "  ".join(f"{L:>5g} s" for L in r["ladder"])]
    for name, col in r["best_snr"].items():
        lines.append(f"  {name:{width}s}  " + "  ".join(f"{v:7.1f}" for v in col))
    for a, b, v in r.get("alike", []):
        lines.append(f"  warning: {a} and {b} are moved alike by these manoeuvres (Z = "
                     f"{r['degree']:g} is {v:.1f} bound std clear once the other may be damaged "
                     "too): a fault on either may end ambiguous between them; a manoeuvre "
                     f"that moves them apart (doublet:{a}, doublet:{b}, schroeder) tells them "
                     "apart")
    if not r["reached"]:
        short = [s for s, col in r["best_snr"].items() if col[-1] < r["snr"]]
        verb, them = ("stays", "it") if len(short) == 1 else ("stay", "them")
        lines.append(f"  warning: {', '.join(short)} {verb} below SNR {r['snr']:g} at "
                     f"Z = {r['degree']:g} in every window up to {r['ladder'][-1]:g} s: "
                     f"faults of that size on {them} may be missed (fly a stronger manoeuvre; "
                     "'fdf-fmu analyse' shows what each manoeuvre can isolate)")
    return "\n".join(lines)
