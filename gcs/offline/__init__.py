"""The offline simulator: the control core closed around the Eq. 5 plant, no network."""

from gcs.offline.simulator import simulate

__all__ = ["simulate"]
