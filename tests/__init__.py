"""sofi-edge's tests, one folder per package (``runtime/``, ``custom_ops/``, ``export/``, ``benchmarks/``).

``tests`` is a package so that the shared helpers in ``tests.support`` are imported as a
package (no test module imports another, none edits ``sys.path``); fixtures live in conftest.py.
"""
