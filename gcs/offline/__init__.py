"""The offline simulator: the control core closed around the Eq. 5 plant, no network."""

from gcs.offline.simulator import RunResult, simulate

__all__ = ["RunResult", "simulate"]
