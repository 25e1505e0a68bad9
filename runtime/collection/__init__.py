"""Collection-scale calibration on a Ray cluster (the ``ray`` extra): ``calibrate_dataset``.

Nothing here imports Ray until it is used: ``from runtime.collection import calibrate_dataset``
works without the extra and raises MissingExtraError (naming it) when called.
"""
from __future__ import annotations


def calibrate_dataset(*args, **kwargs):
    """See ``runtime.collection.ray_calibrate.calibrate_dataset``."""
    from runtime.collection.ray_calibrate import calibrate_dataset as run, require_ray
    require_ray()
    return run(*args, **kwargs)


def read_results(out):
    """See ``runtime.collection.results.read_table``."""
    from runtime.collection.results import read_table
    return read_table(out)
