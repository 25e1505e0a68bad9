"""sofi-edge benchmarks: model-only speed (PyTorch vs onnxruntime vs OpenVINO), FLOPs against the GEMM
peak, engines and precisions, end-to-end stage timing, onnxruntime variants. ``sofi-edge bench`` runs them all (``suite.py``).

Nothing here imports torch at module import: the PyTorch column and the exports load it when asked.
"""

PARTS: tuple[str, ...] = ("models", "engines", "profile", "e2e", "variants")   # the suite's parts, in the order they run
