"""TURBO utility curves: compile profiles into a bundle, load it on the vehicle, allocate.

from curves import Bundle
allocation = Bundle.load("demo.curves.zip").allocate(bandwidth_mbps=150, rtt_ms=20)
"""

from curves.allocate import Allocation
from curves.bundle import Bundle
from curves.errors import BundleError, CurvesInputError, SolverError

__all__ = ["Allocation", "Bundle", "BundleError", "CurvesInputError", "SolverError"]
