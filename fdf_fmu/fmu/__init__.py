"""The FMUs: the interface contract, packaging, the pythonfmu filter FMU and the C plant FMU.

* :mod:`.interface` — every filter FMU variable once, the sentinels, ``decode_outputs``;
* :mod:`.interface_plant` — every plant FMU variable once;
* :mod:`.packaging` — one zip, GUID, unit table and XML writer for every FMU;
* :mod:`.build` — ``build_filter_fmu(spec, out_dir)`` (pythonfmu) and the pass-through
  speed floor; :mod:`.filter_slave` is the slave shipped inside the filter FMU;
* :mod:`.plant` — ``build_plant_fmu(model, out_dir)`` (C source FMU, glue in ``c/``).

Nothing is imported here, so that bundling :mod:`.interface` into the FMU does not pull
in pythonfmu or the builders.
"""

_LAZY = {"build_filter_fmu": "build", "build_passthrough_fmu": "build",
         "collect_bundle": "build", "BundleError": "build"}

__all__ = sorted(_LAZY)


def __getattr__(name):
    if name in _LAZY:
        import importlib
        return getattr(importlib.import_module(f"{__name__}.{_LAZY[name]}"), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
