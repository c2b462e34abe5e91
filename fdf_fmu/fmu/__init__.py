"""The filter as an FMI 2.0 co-simulation FMU (pythonfmu): slave, packaging, build.

``build_filter_fmu(spec, out_dir)`` writes ``FaultDetectionFilter.fmu``;
``build_passthrough_fmu(n_in, n_out, out_dir)`` a bare pythonfmu FMU with the same
variable counts, the speed floor for benchmarks.  The slave modules themselves
(``filter_slave``, ``passthrough_slave``) are shipped inside the FMUs and import only
pythonfmu, numpy and the bundled runtime.
"""

from .build import BundleError, build_filter_fmu, build_passthrough_fmu, collect_bundle

__all__ = ["build_filter_fmu", "build_passthrough_fmu", "collect_bundle", "BundleError"]
