"""Evaluation campaigns: Monte-Carlo detection statistics of the detector on dask.

* :mod:`.config` — campaign files (TOML/JSON) and their validation;
* :mod:`.engine` — chunks of runs as dask tasks over :func:`fdf_fmu.masters.inprocess.run_batch`,
  Parquet per chunk, resume, the FMU agreement check;
* :mod:`.metrics` — false-alarm, missed-detection, isolation, delay and degree statistics;
* :mod:`.worst_case` — the fault-free flight closest to an alarm, the smallest isolated Z;
* :mod:`.report` — ``report.md`` / ``report.html`` with figures;
* :mod:`.cli` — the ``fdf-fmu campaign`` command.
"""

from .config import Campaign, CampaignError, campaign_from_dict, default_campaign_path, load_campaign

__all__ = ["Campaign", "CampaignError", "load_campaign", "campaign_from_dict", "default_campaign_path"]
