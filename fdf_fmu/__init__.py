"""fdf-fmu: Beard-Jones fault detection filter for control-surface damage (Hu & Liu, 2001),
delivered as an FMI 2.0 co-simulation FMU."""

from .model import LinearModel, ModelError, load_model

__version__ = "0.1.0"
__all__ = ["LinearModel", "ModelError", "load_model", "__version__"]
