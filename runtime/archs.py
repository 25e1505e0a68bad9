"""One declared spec per architecture: inputs, outputs, output semantics, aux layers, names.

Torch-free and read by every part that needs an architecture fact: the exporter and
the torch models (``export/``), the metadata the exporter writes and the runtime reads
(``runtime.pipeline.metadata``), decoding (output and line-logit names), query building
(feed names), the benchmarks (display names) and the tests. Adding a fourth
architecture is one ``ArchSpec`` entry in ``ARCH_SPECS`` plus its torch model.
"""
from __future__ import annotations

from dataclasses import dataclass, field

from runtime.constants import INPUT_SIZE, NUM_LINES
from runtime.errors import UnknownArchError

BATCH = "batch"                                  # the symbolic (dynamic) batch axis of every tensor
MAX_BATCH = 1024                                 # the largest batch an export takes (its Dim's max), and the
                                                 # largest fixed batch the runtime pads a call to


@dataclass(frozen=True)
class TensorSpec:
    """A graph input or output: its name and shape (``BATCH`` for the batch axis), float32."""

    name: str
    shape: tuple[int | str, ...]


# Inputs, in the order the graphs take them; every architecture takes a prefix-free subset.
IMAGE = TensorSpec("image", (BATCH, 3, INPUT_SIZE, INPUT_SIZE))
LINES = TensorSpec("lines", (BATCH, NUM_LINES, 3))          # unit homogeneous lines, 0 in padded slots
LINE_MASK = TensorSpec("line_mask", (BATCH, NUM_LINES, 1))  # 1 = a real segment in the slot
SEGS = TensorSpec("segs", (BATCH, NUM_LINES, 4))            # normalised endpoints (SOFI only)

# The camera heads every architecture has (decode.py reads them by these names).
ZVP = TensorSpec("pred_zvp", (BATCH, 3))
FOVY = TensorSpec("pred_fovy", (BATCH, 1))
HL = TensorSpec("pred_hl", (BATCH, 3))
CAMERA_OUTPUTS: tuple[TensorSpec, ...] = (ZVP, FOVY, HL)

# The two kinds of line heads. The metadata's "line_logits" semantics is the comma-joined names.
SCORE_CLASS_LINES: tuple[TensorSpec, ...] = (TensorSpec("pred_line_score_logits", (BATCH, NUM_LINES, 1)),
                                              TensorSpec("pred_line_class_logits", (BATCH, NUM_LINES, 3)))
VERTICAL_HORIZONTAL_LINES: tuple[TensorSpec, ...] = (TensorSpec("pred_vline_logits", (BATCH, NUM_LINES, 1)),
                                                      TensorSpec("pred_hline_logits", (BATCH, NUM_LINES, 1)))


LINE_HEAD_KINDS: tuple[tuple[TensorSpec, ...], ...] = (SCORE_CLASS_LINES, VERTICAL_HORIZONTAL_LINES)
# Every input a graph may take, in graph order: what the runtime can feed.
GRAPH_INPUTS: tuple[TensorSpec, ...] = (IMAGE, LINES, LINE_MASK, SEGS)


def line_logits_kind(heads: tuple[TensorSpec, ...]) -> str:
    """The ``line_logits`` semantics string of a pair of line heads (their comma-joined names)."""
    return ",".join(t.name for t in heads)


# The values each output-semantics key may take: the metadata schema accepts these, decode reads them.
HOMOGENEOUS_KINDS: tuple[str, ...] = ("raw_homogeneous", "unit_homogeneous")
FOVY_KINDS: tuple[str, ...] = ("radians", "radians_sigmoid_pi")      # both radians at the graph output
SEMANTICS_CHOICES: dict[str, tuple[str, ...]] = {
    "zvp": HOMOGENEOUS_KINDS, "hl": HOMOGENEOUS_KINDS, "fovy": FOVY_KINDS,
    "line_logits": tuple(line_logits_kind(kind) for kind in LINE_HEAD_KINDS)}


def head_tails(line_logits: str, num_lines: int) -> dict[str, tuple[int, ...]]:
    """The shape after the batch axis of each head the decoder reads — the camera heads and the line
    heads that ``line_logits`` names — with ``num_lines`` line slots (the model's own count)."""
    tails = {t.name: tuple(t.shape[1:]) for t in CAMERA_OUTPUTS}
    for kind in LINE_HEAD_KINDS:
        if line_logits_kind(kind) == line_logits:
            tails.update({t.name: (num_lines, *t.shape[2:]) for t in kind})
    return tails


def aux_name(key: str, layer: int) -> str:
    """The output name of head ``key`` at auxiliary decoder layer ``layer``."""
    return f"{key}_aux{layer}"


@dataclass(frozen=True)
class TransformerDims:
    """The official configuration's transformer sizes. The torch models are built from these; the runtime
    reads only ``layers`` (through ``ArchSpec.num_aux``)."""

    hidden: int = 256
    heads: int = 8
    layers: int = 6          # encoder layers, and as many decoder layers: each has the heads, the last is the output
    ffn: int = 2048
    enc_points: int = 0      # deformable attention's sampling points per head and level (SOFI's encoder, decoder)
    dec_points: int = 0


@dataclass(frozen=True)
class CheckpointSignature:
    """How an official checkpoint of this architecture is recognised from its state-dict keys.

    It matches when every key of one clause is present; a key ending in "." matches any key
    with that prefix. Signatures are tried by descending ``priority`` (a checkpoint that holds
    a whole other model, like MSCC's CTRL-C, must be tried before that model).
    """

    clauses: tuple[tuple[str, ...], ...]
    priority: int = 0

    def matches(self, keys: set[str]) -> bool:
        def present(pattern: str) -> bool:
            return any(k.startswith(pattern) for k in keys) if pattern.endswith(".") else pattern in keys
        return any(all(present(p) for p in clause) for clause in self.clauses)


@dataclass(frozen=True)
class ArchSpec:
    """Everything declared about one architecture."""

    name: str
    display: str
    inputs: tuple[TensorSpec, ...]
    line_heads: tuple[TensorSpec, ...]
    semantics: dict[str, str]               # zvp / fovy / hl: how decode reads the camera heads
    has_msda: bool                          # deformable attention (exported as GridSample or a custom node)
    checkpoint: CheckpointSignature
    dims: TransformerDims = TransformerDims()
    outputs: tuple[TensorSpec, ...] = field(init=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "outputs", CAMERA_OUTPUTS + self.line_heads)
        object.__setattr__(self, "semantics", {**self.semantics, "line_logits": line_logits_kind(self.line_heads)})

    @property
    def num_aux(self) -> int:
        """The decoder layers before the last one: an export with ``aux`` outputs each one's heads as KEY_auxI."""
        return self.dims.layers - 1

    @property
    def input_names(self) -> tuple[str, ...]:
        return tuple(t.name for t in self.inputs)

    @property
    def output_keys(self) -> tuple[str, ...]:
        """The final layer's output names (the heads' keys)."""
        return tuple(t.name for t in self.outputs)

    def output_names(self, aux: bool = False) -> tuple[str, ...]:
        """The graph's outputs: the final layer's heads, then each auxiliary layer's when ``aux``."""
        names = self.output_keys
        if aux:
            names += tuple(aux_name(k, i) for i in range(self.num_aux) for k in self.output_keys)
        return names


_CTRLC_SEMANTICS = {"zvp": "unit_homogeneous", "fovy": "radians_sigmoid_pi", "hl": "unit_homogeneous"}

ARCH_SPECS: dict[str, ArchSpec] = {
    "sofi": ArchSpec(
        "sofi", "SOFI", (IMAGE, LINES, LINE_MASK, SEGS), SCORE_CLASS_LINES,
        {"zvp": "raw_homogeneous", "fovy": "radians", "hl": "raw_homogeneous"}, has_msda=True,
        # level_embed alone is any Deformable-DETR's: with it, a key only SOFI's line branch has.
        checkpoint=CheckpointSignature((("transformer.level_embed", "input_line_geometric_proj."),
                                        ("transformer.level_embed", "line_class_embed.")), priority=1),
        dims=TransformerDims(enc_points=32, dec_points=8)),
    "ctrlc": ArchSpec(
        "ctrlc", "CTRL-C", (IMAGE, LINES, LINE_MASK), VERTICAL_HORIZONTAL_LINES, _CTRLC_SEMANTICS, has_msda=False,
        checkpoint=CheckpointSignature((("input_line_proj.weight", "transformer.decoder.norm.weight"),))),
    "mscc": ArchSpec(
        "mscc", "MSCC", (IMAGE, LINES, LINE_MASK), VERTICAL_HORIZONTAL_LINES, _CTRLC_SEMANTICS, has_msda=False,
        checkpoint=CheckpointSignature((("ctrlc.transformer.",),), priority=2)),
}
ARCHS: tuple[str, ...] = tuple(ARCH_SPECS)

# What each architecture's heads mean, as written into (and read from) the model metadata.
OUTPUT_SEMANTICS: dict[str, dict[str, str]] = {name: spec.semantics for name, spec in ARCH_SPECS.items()}


def get_arch(name: str) -> ArchSpec:
    """The spec of architecture ``name``; ``UnknownArchError`` naming the choices otherwise."""
    try:
        return ARCH_SPECS[name]
    except KeyError:
        raise UnknownArchError(f"unknown arch {name!r}; choose one of {', '.join(ARCHS)}.") from None


def guess_arch(keys) -> str | None:
    """Which architecture a set of checkpoint state-dict keys belongs to, if any."""
    keys = set(keys)
    for spec in sorted(ARCH_SPECS.values(), key=lambda s: -s.checkpoint.priority):
        if spec.checkpoint.matches(keys):
            return spec.name
    return None
