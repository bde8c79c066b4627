"""forensic: offline log forensics for platoons of connected and automated vehicles.

Data flows one way: ``ingest`` -> common trace -> ``forensic`` (model, observer bank,
replayer) -> findings -> ``reports``.
"""

__version__ = "0.1.0"
