"""The project's errors: one root, :class:`FdfError`, so a caller (and the CLI) can catch
every user-facing failure of fdf-fmu in one place.

Each class keeps the builtin it always derived from (``ValueError`` for bad values,
``RuntimeError`` for a failed build or run), so ``except ValueError`` still works.
The module imports nothing: the runtime bundled into the FMU ships it too.
"""

__all__ = ["FdfError", "ModelError", "DesignError", "KernelInputError", "ScenarioError",
           "ManoeuvreError", "CampaignError", "CampaignOutputError", "PlantFMUBuildError",
           "BundleError", "CosimError", "SSPError", "LibcosimError"]


class FdfError(Exception):
    """Root of every error fdf-fmu raises on purpose; the message names the problem
    and the value."""


class ModelError(FdfError, ValueError):
    """A model file is missing something or holds an invalid value."""


class DesignError(FdfError, ValueError):
    """The requested filter cannot be designed (the message says which condition fails)."""


class KernelInputError(FdfError, ValueError):
    """A value given to the runtime kernel is invalid; the message names it."""


class ScenarioError(FdfError, ValueError):
    """A scenario value is invalid; the message names it."""


class ManoeuvreError(FdfError, ValueError):
    """An unknown manoeuvre or an invalid manoeuvre file."""


class CampaignError(FdfError, ValueError):
    """A campaign file is invalid; the message names the field and the value."""


class CampaignOutputError(FdfError, RuntimeError):
    """A campaign's output folder cannot be used (e.g. it holds another campaign)."""


class PlantFMUBuildError(FdfError, RuntimeError):
    """The plant FMU could not be generated, compiled or packed."""


class BundleError(FdfError, RuntimeError):
    """The runtime cannot be bundled into the FMU (e.g. it imports what the host may lack)."""


class CosimError(FdfError, RuntimeError):
    """An FMU refused a call; the message carries the FMU's logged reason."""


class SSPError(FdfError, RuntimeError):
    """The SSP package could not be written or simulated."""


class LibcosimError(FdfError, RuntimeError):
    """libcosim refused the system or a step."""
