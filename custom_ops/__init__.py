"""Native kernels of sofi-edge: ``msda`` (onnxruntime custom op) and ``lsd`` (line segment detector).

Each subpackage holds a kernel's sources and its Python binding; ``build`` compiles them.
"""
