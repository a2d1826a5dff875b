"""vat: visual asset tracking from Spot CAM+ ring-camera surveys.

The pipeline, one module per stage, in order:
``survey`` (input) -> ``undistort`` -> ``detect`` -> ``track`` -> ``identify`` ->
``reconstruct`` -> ``model`` -> ``inventory``; ``evaluate`` scores any of them against
``truth/``; ``simulate`` writes surveys with exact truth.  Geometry lives in ``geometry``,
configuration in ``config``.
"""
__version__ = "0.1.0"
