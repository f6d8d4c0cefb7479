#!/usr/bin/env python3
"""One-time converter: the published SeeQ-3B Orbax checkpoint -> a seeq-serve checkpoint directory.

    python tools/convert_orbax.py --orbax DIR --tokenizer PATH --norm-stats EMBODIMENT=PATH [...] --out DIR \
        [--network target|online] [--dtype float32|bfloat16] [--max-shard-gb 5] [--action-horizon 50]

Input: the Orbax (OCDBT) params-only checkpoint the SeeQ training code writes
(`params/critic/params/{q_network,target_q_network,q_head,target_q_head}/...`, NNX leaves ending in `/value`).
Output (README, "Checkpoint directory format"): `config.json`, `model.safetensors` (or shards plus
`model.safetensors.index.json`), `tokenizer.json` and `norm_stats.json`.

Every dimension is read off the tensor shapes, so the same code converts SeeQ-3B and a tiny test checkpoint.
The checkpoint is read one leaf at a time (Orbax partial restore) and each leaf's tensors are written straight
into the safetensors file(s), so converting 3B needs about one stacked leaf of RAM, not the whole model.

Layouts (each checked against the source named; see tools/tests/test_convert_orbax.py for the numerical
checks of every one of them):

  openpi `gemma.py` (big_vision Gemma, layers scanned on a leading depth axis L):
    llm/embedder/input_embedding     [V, D]            -> language_model.model.embed_tokens.weight [V, D]
    llm/layers/attn/q_einsum/w       [L, N, D, H]      "BTD,NDH->BTNH"  -> layers.i.self_attn.q_proj.weight [N*H, D]
    llm/layers/attn/kv_einsum/w      [L, 2, K, D, H]   "BSD,2KDH->2BSKH" -> k_proj / v_proj.weight [K*H, D]
    llm/layers/attn/qkv_einsum/w     [L, 3, N, D, H]   (only when N == K) -> q/k/v_proj.weight
    llm/layers/attn/attn_vec_einsum/w [L, N, H, D]     "BTNH,NHD->BTD"  -> layers.i.self_attn.o_proj.weight [D, N*H]
    llm/layers/mlp/gating_einsum     [L, 2, D, F]      gelu(x@w[0]) * (x@w[1]) -> mlp.gate_proj / up_proj.weight [F, D]
    llm/layers/mlp/linear            [L, F, D]         -> mlp.down_proj.weight [D, F]
    llm/layers/pre_attention_norm/scale [L, D]         -> layers.i.input_layernorm.weight
    llm/layers/pre_ffw_norm/scale    [L, D]            -> layers.i.post_attention_layernorm.weight
    llm/final_norm/scale             [D]               -> language_model.model.norm.weight
    (openpi RMSNorm multiplies by (1 + scale); transformers' GemmaRMSNorm multiplies by (1 + weight): copied as is.)
  openpi `siglip.py` (big_vision ViT, scan=True, pool_type="none", num_classes = LLM width):
    img/embedding/kernel             [P, P, C, W] (HWIO) -> vision_tower.vision_model.embeddings.patch_embedding.weight [W, C, P, P]
    img/pos_embedding                [1, T, W]         -> ...embeddings.position_embedding.weight [T, W]
    img/Transformer/encoderblock/LayerNorm_0|1/{scale,bias} [Lv, W] -> encoder.layers.i.layer_norm1|2.{weight,bias}
    .../MultiHeadDotProductAttention_0/{query,key,value}/kernel [Lv, W, h, d] -> self_attn.{q,k,v}_proj.weight [h*d, W]
    .../MultiHeadDotProductAttention_0/{query,key,value}/bias   [Lv, h, d]    -> self_attn.{q,k,v}_proj.bias [h*d]
    .../MultiHeadDotProductAttention_0/out/kernel [Lv, h, d, W] -> self_attn.out_proj.weight [W, h*d]
    .../MlpBlock_0/Dense_0|1/{kernel,bias}  [Lv, W, M] / [Lv, M, W] -> mlp.fc1|fc2.{weight (transposed), bias}
    img/Transformer/encoder_norm/{scale,bias} [W]      -> vision_tower.vision_model.post_layernorm.{weight,bias}
    img/head/{kernel,bias}           [W, D]            -> multi_modal_projector.linear.{weight [D, W], bias}
  SeeQ heads (generalist-value-functions `value_functions/networks/paligemma.py`, `heads.py`; flax nnx.Linear
  kernels are [in, out], torch Linear weights are [out, in]):
    cls_token [1, 1, D] -> seeq.value_token [D];  action_proj/{kernel [A, D], bias [D]} -> seeq.action_proj.{weight [D, A], bias}
    <head>/linear/{kernel [D, 1], bias [1]} -> seeq.q_head.{weight [1, D], bias [1]};  state_proj: unused, skipped.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import re
import shutil
import sys
import tempfile
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path

os.environ.setdefault("JAX_PLATFORMS", "cpu")

import numpy as np

CAMERAS = ("base_0_rgb", "left_wrist_0_rgb", "right_wrist_0_rgb")
NETWORKS = {"target": ("target_q_network", "target_q_head"), "online": ("q_network", "q_head")}
PAD_ID, EOS_ID, BOS_ID = 0, 1, 2
ST_DTYPES = {"float32": "F32", "bfloat16": "BF16"}
# Leaves of a network that are known and deliberately not converted.
IGNORED_PREFIXES = ("state_proj/",)
# Leaves that would change what the network computes; converting without them would be silently wrong.
UNSUPPORTED = (
    (re.compile(r"lora"), "LoRA adapters (merge them into the base weights before converting)"),
    (re.compile(r"^cls_layer_norm/"), "a LayerNorm on the CLS features (use_layernorm=True), which seeq-serve does not run"),
    (re.compile(r"^llm/.*_1(/|$)"), "a second Gemma expert (pi0-style action expert), not a SeeQ critic"),
    (re.compile(r"^llm/.*norm[^/]*/Dense_0/"), "adaptive RMSNorm (adaRMS), not a SeeQ critic"),
)


class ConversionError(Exception):
    """A problem with the inputs; main() prints it and exits 1."""


def log(msg: str) -> None:
    print(f"[convert_orbax] {msg}", file=sys.stderr, flush=True)


# ----------------------------------------------------------------------------------------------------------------
# Reading the Orbax checkpoint
# ----------------------------------------------------------------------------------------------------------------
def _is_orbax_item(path: Path) -> bool:
    return path.is_dir() and any((path / f).exists() for f in ("_METADATA", "manifest.ocdbt", "checkpoint"))


def locate_orbax_item(path: Path) -> Path:
    """The directory holding the params item: DIR itself, DIR/params, or DIR/<step>/params."""
    if not path.is_dir():
        raise ConversionError(f"--orbax {path}: not a directory")
    candidates = [path, path / "params"] + sorted(p / "params" for p in path.iterdir() if p.is_dir())
    found = [c for c in candidates if _is_orbax_item(c)]
    if not found:
        raise ConversionError(
            f"--orbax {path}: no Orbax checkpoint found (looked for _METADATA / manifest.ocdbt in {path}, "
            f"{path / 'params'} and {path}/*/params); contents: {sorted(p.name for p in path.iterdir())[:20]}"
        )
    if len(found) > 1 and found[0] != path:
        raise ConversionError(f"--orbax {path}: several Orbax checkpoints found, pass one of: {[str(f) for f in found]}")
    return found[0]


@dataclass(frozen=True)
class LeafInfo:
    path: tuple  # the original keys, for restoring
    shape: tuple[int, ...]
    dtype: str


class OrbaxReader:
    """Reads the tree metadata once, then restores single leaves as numpy arrays on the CPU."""

    def __init__(self, item_dir: Path):
        try:
            import orbax.checkpoint as ocp
        except ImportError as e:  # pragma: no cover - environment problem
            raise ConversionError(f"orbax-checkpoint is required ({e}); pip install -r tools/requirements-test.txt") from e
        self._ocp = ocp
        self.item_dir = item_dir.resolve()
        self._ckptr = ocp.PyTreeCheckpointer()
        try:
            meta = self._ckptr.metadata(self.item_dir)
        except Exception as e:
            raise ConversionError(f"cannot read the Orbax metadata of {self.item_dir}: {type(e).__name__}: {e}") from e
        tree = getattr(meta, "item_metadata", meta)
        tree = getattr(tree, "tree", tree)
        self.leaves: dict[tuple[str, ...], LeafInfo] = {}
        self._walk(tree, ())
        if not self.leaves:
            raise ConversionError(f"the Orbax checkpoint {self.item_dir} has no array leaves")

    def _walk(self, node, path: tuple) -> None:
        if isinstance(node, Mapping):
            for k, v in node.items():
                self._walk(v, path + (k,))
        elif isinstance(node, (list, tuple)):
            raise ConversionError(
                f"unexpected list container at {'/'.join(map(str, path))} in the checkpoint tree; "
                "the SeeQ tree is nested dicts only"
            )
        else:
            shape = getattr(node, "shape", None)
            if shape is None:
                return  # scalars / empty placeholders carry no weights
            dtype = getattr(node, "dtype", None)
            self.leaves[tuple(str(k) for k in path)] = LeafInfo(path, tuple(int(s) for s in shape), str(dtype))

    def restore(self, leaf: LeafInfo) -> np.ndarray:
        ocp = self._ocp
        item: dict = {}
        args: dict = {}
        node_i, node_a = item, args
        for k in leaf.path[:-1]:
            node_i = node_i.setdefault(k, {})
            node_a = node_a.setdefault(k, {})
        node_i[leaf.path[-1]] = 0
        node_a[leaf.path[-1]] = ocp.RestoreArgs(restore_type=np.ndarray)
        try:
            out = self._ckptr.restore(
                self.item_dir, args=ocp.args.PyTreeRestore(item=item, restore_args=args, partial_restore=True)
            )
        except TypeError:  # orbax without partial_restore: restore the item and pick the leaf (uses more RAM)
            out = self._ckptr.restore(self.item_dir, args=ocp.args.PyTreeRestore(item=item, restore_args=args))
        for k in leaf.path:
            out = out[k]
        arr = np.asarray(out)
        if tuple(arr.shape) != leaf.shape:
            raise ConversionError(f"restored {'/'.join(map(str, leaf.path))} has shape {arr.shape}, metadata says {leaf.shape}")
        return arr

    def close(self) -> None:
        close = getattr(self._ckptr, "close", None)
        if close:
            close()


def _fmt_leaf(name: str, info: LeafInfo) -> str:
    return f"  {name} {list(info.shape)} {info.dtype}"


def _listing(leaves: Mapping[str, LeafInfo], limit: int = 80) -> str:
    lines = [_fmt_leaf(n, i) for n, i in sorted(leaves.items())]
    if len(lines) > limit:
        lines = lines[:limit] + [f"  ... ({len(lines) - limit} more)"]
    return "\n".join(lines)


def select_network(all_leaves: Mapping[tuple[str, ...], LeafInfo], network: str):
    """Returns ({rel name: leaf} of the network, {rel name: leaf} of its head, description of where they are).

    Tolerant to the nesting above the network (`params/critic/params/...`, `critic/params/...`, nothing) and to
    the NNX `/value` suffix; rel names drop a leading `PaliGemma/`.
    """
    net_key, head_key = NETWORKS[network]

    def collect(key: str):
        out: dict[str, LeafInfo] = {}
        prefixes = set()
        for path, info in all_leaves.items():
            if key not in path:
                continue
            i = path.index(key)
            prefixes.add(path[: i + 1])
            rel = list(path[i + 1 :])
            if rel and rel[-1] == "value":
                rel = rel[:-1]
            if rel and rel[0] == "PaliGemma":
                rel = rel[1:]
            name = "/".join(rel)
            if name in out:
                raise ConversionError(f"two leaves map to {key}/{name}: check the checkpoint tree")
            out[name] = info
        if len(prefixes) > 1:
            raise ConversionError(f"'{key}' occurs at several places in the tree: {['/'.join(p) for p in sorted(prefixes)]}")
        return out, ("/".join(next(iter(prefixes))) if prefixes else None)

    net, net_where = collect(net_key)
    head, head_where = collect(head_key)
    if not net or not head:
        tops = sorted({"/".join(p[: min(len(p), 4)]) for p in all_leaves})
        missing = [k for k, v in ((net_key, net), (head_key, head)) if not v]
        raise ConversionError(
            f"--network {network} needs '{net_key}' and '{head_key}' in the checkpoint, but found no "
            f"{' / '.join(repr(m) for m in missing)}. Subtrees found (first 4 levels):\n  " + "\n  ".join(tops[:40])
        )
    return net, head, (net_where, head_where)


# ----------------------------------------------------------------------------------------------------------------
# Planning the output tensors
# ----------------------------------------------------------------------------------------------------------------
@dataclass
class OutTensor:
    name: str
    shape: tuple[int, ...]
    source: str  # a key of Plan.sources
    fn: Callable[[np.ndarray], np.ndarray]


@dataclass
class Plan:
    dims: dict
    sources: dict[str, LeafInfo]
    tensors: list[OutTensor] = field(default_factory=list)


class _Leaves:
    """Name lookups that record what is missing, so one error can list everything."""

    def __init__(self, leaves: Mapping[str, LeafInfo], where: str):
        self.leaves = dict(leaves)
        self.where = where
        # the real path of a missing backbone leaf, with the PaliGemma level the others have
        self.pg = any("/PaliGemma/" in "/".join(map(str, i.path)) for i in self.leaves.values())
        self.used: set[str] = set()
        self.missing: list[str] = []

    def has(self, name: str) -> bool:
        return name in self.leaves

    def get(self, name: str) -> LeafInfo | None:
        if name not in self.leaves:
            shown = f"PaliGemma/{name}" if self.pg and name.startswith(("llm/", "img/")) else name
            self.missing.append(f"{self.where}/{shown}")
            return None
        self.used.add(name)
        return self.leaves[name]


def _shape_error(name: str, got, expected: str) -> ConversionError:
    return ConversionError(f"{name}: shape {list(got)} does not fit the expected layout {expected}")


def build_plan(net_leaves: Mapping[str, LeafInfo], head_leaves: Mapping[str, LeafInfo], where, allow_unknown: bool) -> Plan:
    net_where, head_where = where
    net = _Leaves(net_leaves, net_where)
    head = _Leaves(head_leaves, head_where)

    problems = []
    for name in net_leaves:
        for pattern, why in UNSUPPORTED:
            if pattern.search(name):
                problems.append(f"{net_where}/{name}: {why}")
    if problems:
        raise ConversionError("the checkpoint holds weights this converter cannot map:\n  " + "\n  ".join(problems))

    P = "llm/layers/"
    V = "img/Transformer/"
    use_qkv = net.has(P + "attn/qkv_einsum/w") and not net.has(P + "attn/q_einsum/w")
    scanned_vision = net.has(V + "encoderblock/LayerNorm_0/scale") or not net.has(V + "encoderblock_0/LayerNorm_0/scale")

    req = {}
    for n in ["llm/embedder/input_embedding", P + "attn/attn_vec_einsum/w", P + "mlp/gating_einsum", P + "mlp/linear",
              P + "pre_attention_norm/scale", P + "pre_ffw_norm/scale", "llm/final_norm/scale",
              "img/embedding/kernel", "img/embedding/bias", "img/pos_embedding",
              V + "encoder_norm/scale", V + "encoder_norm/bias", "img/head/kernel", "img/head/bias",
              "cls_token", "action_proj/kernel", "action_proj/bias"]:
        req[n] = net.get(n)
    for n in ([P + "attn/qkv_einsum/w"] if use_qkv else [P + "attn/q_einsum/w", P + "attn/kv_einsum/w"]):
        req[n] = net.get(n)
    block_parts = [f"LayerNorm_{j}/{p}" for j in (0, 1) for p in ("scale", "bias")]
    block_parts += [f"MultiHeadDotProductAttention_0/{m}/{p}" for m in ("query", "key", "value", "out") for p in ("kernel", "bias")]
    block_parts += [f"MlpBlock_0/Dense_{j}/{p}" for j in (0, 1) for p in ("kernel", "bias")]
    vision_depth = None
    if scanned_vision:
        for bp in block_parts:
            req[V + "encoderblock/" + bp] = net.get(V + "encoderblock/" + bp)
    else:
        idx = sorted({int(m.group(1)) for n in net_leaves if (m := re.match(r"img/Transformer/encoderblock_(\d+)/", n))})
        vision_depth = len(idx)
        if idx != list(range(vision_depth)):
            raise ConversionError(f"vision blocks are not numbered 0..n-1: {idx}")
        for i in idx:
            for bp in block_parts:
                req[f"{V}encoderblock_{i}/{bp}"] = net.get(f"{V}encoderblock_{i}/{bp}")
    hk = "linear/" if head.has("linear/kernel") or not head.has("kernel") else ""
    req["head:kernel"] = head.get(hk + "kernel")
    req["head:bias"] = head.get(hk + "bias")

    if net.missing or head.missing:
        raise ConversionError(
            "required leaves are missing from the checkpoint:\n  " + "\n  ".join(net.missing + head.missing)
            + f"\nleaves found under {net_where}:\n{_listing(net.leaves)}"
            + f"\nleaves found under {head_where}:\n{_listing(head.leaves)}"
        )
    unknown = sorted(n for n in net.leaves if n not in net.used and not n.startswith(IGNORED_PREFIXES))
    unknown += sorted(f"{head_where}/{n}" for n in head.leaves if n not in head.used)
    if unknown:
        msg = "leaves this converter does not know (they would be dropped):\n  " + "\n  ".join(unknown)
        if not allow_unknown:
            raise ConversionError(msg + "\npass --allow-unknown to convert anyway")
        log("warning: " + msg)

    s = {n: i.shape for n, i in req.items()}

    # ---- dims, every one from a shape, each cross-checked
    vocab, width = _expect(s, "llm/embedder/input_embedding", 2, "[vocab, width]")
    if use_qkv:
        depth, three, heads, w2, head_dim = _expect(s, P + "attn/qkv_einsum/w", 5, "[depth, 3, heads, width, head_dim]")
        kv_heads = heads
        if three != 3 or w2 != width:
            raise _shape_error(P + "attn/qkv_einsum/w", s[P + "attn/qkv_einsum/w"], f"[depth, 3, heads, {width}, head_dim]")
    else:
        depth, heads, w2, head_dim = _expect(s, P + "attn/q_einsum/w", 4, "[depth, heads, width, head_dim]")
        kvs = s[P + "attn/kv_einsum/w"]
        if len(kvs) != 5 or kvs[0] != depth or kvs[1] != 2 or kvs[3] != width or kvs[4] != head_dim or w2 != width:
            raise _shape_error(P + "attn/kv_einsum/w", kvs, f"[{depth}, 2, kv_heads, {width}, {head_dim}]")
        kv_heads = kvs[2]
    if heads % kv_heads:
        raise ConversionError(f"{heads} query heads are not a multiple of {kv_heads} kv heads")
    _check(s, P + "attn/attn_vec_einsum/w", (depth, heads, head_dim, width), "[depth, heads, head_dim, width]")
    g = s[P + "mlp/gating_einsum"]
    if len(g) != 4 or g[:3] != (depth, 2, width):
        raise _shape_error(P + "mlp/gating_einsum", g, f"[{depth}, 2, {width}, mlp]")
    mlp = g[3]
    _check(s, P + "mlp/linear", (depth, mlp, width), "[depth, mlp, width]")
    for n in ("pre_attention_norm/scale", "pre_ffw_norm/scale"):
        _check(s, P + n, (depth, width), "[depth, width]")
    _check(s, "llm/final_norm/scale", (width,), "[width]")

    patch, patch2, channels, vwidth = _expect(s, "img/embedding/kernel", 4, "[patch, patch, channels, width] (HWIO)")
    if patch != patch2:
        raise _shape_error("img/embedding/kernel", s["img/embedding/kernel"], "square patches")
    _check(s, "img/embedding/bias", (vwidth,), "[width]")
    one, ntok, w3 = _expect(s, "img/pos_embedding", 3, "[1, tokens, width]")
    side = math.isqrt(ntok)
    if one != 1 or w3 != vwidth or side * side != ntok:
        raise _shape_error("img/pos_embedding", s["img/pos_embedding"], f"[1, side^2, {vwidth}]")
    image_size = side * patch

    def blk(bp, i=None):
        return (V + "encoderblock/" + bp) if scanned_vision else f"{V}encoderblock_{i}/{bp}"

    lead: tuple[int, ...] = ()  # the depth axis of scanned blocks
    qk = s[blk("MultiHeadDotProductAttention_0/query/kernel", 0)]
    if scanned_vision:
        if len(qk) != 4:
            raise _shape_error(blk("MultiHeadDotProductAttention_0/query/kernel"), qk, "[depth, width, heads, head_dim]")
        vision_depth, _, vheads, vhead_dim = qk
        lead = (vision_depth,)
    else:
        if len(qk) != 3:
            raise _shape_error(blk("MultiHeadDotProductAttention_0/query/kernel", 0), qk, "[width, heads, head_dim]")
        _, vheads, vhead_dim = qk
    vmlp = s[blk("MlpBlock_0/Dense_0/kernel", 0)][-1]
    expected_block = {
        "LayerNorm_0/scale": (vwidth,), "LayerNorm_0/bias": (vwidth,), "LayerNorm_1/scale": (vwidth,), "LayerNorm_1/bias": (vwidth,),
        "MultiHeadDotProductAttention_0/out/kernel": (vheads, vhead_dim, vwidth), "MultiHeadDotProductAttention_0/out/bias": (vwidth,),
        "MlpBlock_0/Dense_0/kernel": (vwidth, vmlp), "MlpBlock_0/Dense_0/bias": (vmlp,),
        "MlpBlock_0/Dense_1/kernel": (vmlp, vwidth), "MlpBlock_0/Dense_1/bias": (vwidth,),
    }
    for m in ("query", "key", "value"):
        expected_block[f"MultiHeadDotProductAttention_0/{m}/kernel"] = (vwidth, vheads, vhead_dim)
        expected_block[f"MultiHeadDotProductAttention_0/{m}/bias"] = (vheads, vhead_dim)
    for bp, shp in expected_block.items():
        for i in ([None] if scanned_vision else range(vision_depth)):
            _check(s, blk(bp, i), lead + shp, str(list(lead + shp)))
    _check(s, V + "encoder_norm/scale", (vwidth,), "[width]")
    _check(s, V + "encoder_norm/bias", (vwidth,), "[width]")
    _check(s, "img/head/kernel", (vwidth, width), "[vision width, llm width]")
    _check(s, "img/head/bias", (width,), "[llm width]")

    _check(s, "cls_token", (1, 1, width), "[1, 1, width]")
    ap = s["action_proj/kernel"]
    if len(ap) != 2 or ap[1] != width:
        raise _shape_error("action_proj/kernel", ap, f"[action_dim, {width}]")
    action_dim = ap[0]
    _check(s, "action_proj/bias", (width,), "[width]")
    _check(s, "head:kernel", (width, 1), "[width, 1]")
    _check(s, "head:bias", (1,), "[1]")

    dims = dict(vocab=vocab, width=width, depth=depth, heads=heads, kv_heads=kv_heads, head_dim=head_dim, mlp=mlp,
                patch=patch, channels=channels, vwidth=vwidth, vdepth=vision_depth, vheads=vheads, vhead_dim=vhead_dim,
                vmlp=vmlp, image_size=image_size, image_tokens=ntok, action_dim=action_dim)

    plan = Plan(dims=dims, sources=req)
    add = plan.tensors.append
    LM, VM = "language_model.model.", "vision_tower.vision_model."

    # ---- Gemma
    add(OutTensor(LM + "embed_tokens.weight", (vocab, width), "llm/embedder/input_embedding", lambda a: a))

    def heads_in(w):  # [n, D, h] -> [n*h, D]   ("BTD,NDH->BTNH", torch row index n*h_dim + h)
        n, d, h = w.shape
        return w.transpose(0, 2, 1).reshape(n * h, d)

    if use_qkv:
        for i in range(depth):
            for j, proj in enumerate("qkv"):
                add(OutTensor(f"{LM}layers.{i}.self_attn.{proj}_proj.weight", (heads * head_dim, width),
                              P + "attn/qkv_einsum/w", lambda a, i=i, j=j: heads_in(a[i, j])))
    else:
        for i in range(depth):
            add(OutTensor(f"{LM}layers.{i}.self_attn.q_proj.weight", (heads * head_dim, width),
                          P + "attn/q_einsum/w", lambda a, i=i: heads_in(a[i])))
        for i in range(depth):
            for j, proj in enumerate("kv"):
                add(OutTensor(f"{LM}layers.{i}.self_attn.{proj}_proj.weight", (kv_heads * head_dim, width),
                              P + "attn/kv_einsum/w", lambda a, i=i, j=j: heads_in(a[i, j])))
    for i in range(depth):  # "BTNH,NHD->BTD": o_proj[d, n*h_dim + h] = w[n, h, d]
        add(OutTensor(f"{LM}layers.{i}.self_attn.o_proj.weight", (width, heads * head_dim), P + "attn/attn_vec_einsum/w",
                      lambda a, i=i: a[i].reshape(heads * head_dim, width).T))
    for i in range(depth):
        for j, proj in enumerate(("gate_proj", "up_proj")):  # gelu(x @ w[0]) * (x @ w[1])
            add(OutTensor(f"{LM}layers.{i}.mlp.{proj}.weight", (mlp, width), P + "mlp/gating_einsum",
                          lambda a, i=i, j=j: a[i, j].T))
    for i in range(depth):
        add(OutTensor(f"{LM}layers.{i}.mlp.down_proj.weight", (width, mlp), P + "mlp/linear", lambda a, i=i: a[i].T))
    for src, dst in (("pre_attention_norm/scale", "input_layernorm"), ("pre_ffw_norm/scale", "post_attention_layernorm")):
        for i in range(depth):
            add(OutTensor(f"{LM}layers.{i}.{dst}.weight", (width,), P + src, lambda a, i=i: a[i]))
    add(OutTensor(LM + "norm.weight", (width,), "llm/final_norm/scale", lambda a: a))

    # ---- SigLIP
    add(OutTensor(VM + "embeddings.patch_embedding.weight", (vwidth, channels, patch, patch), "img/embedding/kernel",
                  lambda a: a.transpose(3, 2, 0, 1)))  # HWIO -> OIHW
    add(OutTensor(VM + "embeddings.patch_embedding.bias", (vwidth,), "img/embedding/bias", lambda a: a))
    add(OutTensor(VM + "embeddings.position_embedding.weight", (ntok, vwidth), "img/pos_embedding",
                  lambda a: a.reshape(ntok, vwidth)))

    def layer(a, i):
        return a[i] if scanned_vision else a

    hd = vheads * vhead_dim
    block_map = [
        ("LayerNorm_0/scale", "layer_norm1.weight", (vwidth,), lambda x: x),
        ("LayerNorm_0/bias", "layer_norm1.bias", (vwidth,), lambda x: x),
        ("LayerNorm_1/scale", "layer_norm2.weight", (vwidth,), lambda x: x),
        ("LayerNorm_1/bias", "layer_norm2.bias", (vwidth,), lambda x: x),
    ]
    for m, p in (("query", "q_proj"), ("key", "k_proj"), ("value", "v_proj")):
        # DenseGeneral(features=(h, d)): y[h, d] = sum_w x[w] k[w, h, d] + b[h, d]
        block_map.append((f"MultiHeadDotProductAttention_0/{m}/kernel", f"self_attn.{p}.weight", (hd, vwidth),
                          lambda x: x.reshape(vwidth, hd).T))
        block_map.append((f"MultiHeadDotProductAttention_0/{m}/bias", f"self_attn.{p}.bias", (hd,), lambda x: x.reshape(hd)))
    # DenseGeneral(axis=(-2, -1)): y[w] = sum_{h, d} x[h, d] k[h, d, w] + b[w]
    block_map.append(("MultiHeadDotProductAttention_0/out/kernel", "self_attn.out_proj.weight", (vwidth, hd),
                      lambda x: x.reshape(hd, vwidth).T))
    block_map.append(("MultiHeadDotProductAttention_0/out/bias", "self_attn.out_proj.bias", (vwidth,), lambda x: x))
    block_map += [
        ("MlpBlock_0/Dense_0/kernel", "mlp.fc1.weight", (vmlp, vwidth), lambda x: x.T),
        ("MlpBlock_0/Dense_0/bias", "mlp.fc1.bias", (vmlp,), lambda x: x),
        ("MlpBlock_0/Dense_1/kernel", "mlp.fc2.weight", (vwidth, vmlp), lambda x: x.T),
        ("MlpBlock_0/Dense_1/bias", "mlp.fc2.bias", (vwidth,), lambda x: x),
    ]
    for src, dst, shp, f in block_map:
        for i in range(vision_depth):
            add(OutTensor(f"{VM}encoder.layers.{i}.{dst}", shp, blk(src, i), lambda a, i=i, f=f: f(layer(a, i))))
    add(OutTensor(VM + "post_layernorm.weight", (vwidth,), V + "encoder_norm/scale", lambda a: a))
    add(OutTensor(VM + "post_layernorm.bias", (vwidth,), V + "encoder_norm/bias", lambda a: a))
    add(OutTensor("multi_modal_projector.linear.weight", (width, vwidth), "img/head/kernel", lambda a: a.T))
    add(OutTensor("multi_modal_projector.linear.bias", (width,), "img/head/bias", lambda a: a))

    # ---- SeeQ heads
    add(OutTensor("seeq.action_proj.weight", (width, action_dim), "action_proj/kernel", lambda a: a.T))
    add(OutTensor("seeq.action_proj.bias", (width,), "action_proj/bias", lambda a: a))
    add(OutTensor("seeq.value_token", (width,), "cls_token", lambda a: a.reshape(width)))
    add(OutTensor("seeq.q_head.weight", (1, width), "head:kernel", lambda a: a.T))
    add(OutTensor("seeq.q_head.bias", (1,), "head:bias", lambda a: a))
    return plan


def _expect(s, name, ndim, desc):
    if len(s[name]) != ndim:
        raise _shape_error(name, s[name], desc)
    return s[name]


def _check(s, name, shape, desc):
    if tuple(s[name]) != tuple(shape):
        raise _shape_error(name, s[name], f"{desc} = {list(shape)}")


# ----------------------------------------------------------------------------------------------------------------
# Writing safetensors, streamed
# ----------------------------------------------------------------------------------------------------------------
class SafetensorsWriter:
    """Writes tensors in plan order into one file, or shards of at most max_shard_bytes, as they are produced.

    The layout (8-byte little-endian header length, JSON header with data_offsets, raw little-endian data) is
    the safetensors format; the tests read the result back with the safetensors library.
    """

    def __init__(self, out_dir: Path, tensors: list[tuple[str, tuple[int, ...]]], dtype: str, max_shard_bytes: int):
        self.out_dir = out_dir
        self.dtype = dtype
        itemsize = 4 if dtype == "float32" else 2
        sizes = [(n, shp, int(np.prod(shp, dtype=np.int64)) * itemsize) for n, shp in tensors]
        self.total = sum(sz for _, _, sz in sizes)
        shards: list[list] = [[]]
        used = 0
        if self.total > max_shard_bytes:
            for entry in sizes:
                if shards[-1] and used + entry[2] > max_shard_bytes:
                    shards.append([])
                    used = 0
                shards[-1].append(entry)
                used += entry[2]
        else:
            shards = [sizes]
        n = len(shards)
        self.files = ["model.safetensors"] if n == 1 else [f"model-{k + 1:05d}-of-{n:05d}.safetensors" for k in range(n)]
        self.order = [(name, k) for k, shard in enumerate(shards) for name, _, _ in shard]
        self.sizes = {name: sz for name, _, sz in sizes}
        self._headers = []
        for shard in shards:
            header: dict = {"__metadata__": {"format": "pt"}}
            off = 0
            for name, shp, sz in shard:
                header[name] = {"dtype": ST_DTYPES[dtype], "shape": list(shp), "data_offsets": [off, off + sz]}
                off += sz
            self._headers.append(header)
        self._pos = 0
        self._fh = None
        self._cur = -1

    def _open(self, k: int) -> None:
        if self._fh:
            self._fh.close()
        raw = json.dumps(self._headers[k], separators=(",", ":")).encode()
        raw += b" " * (-len(raw) % 8)
        self._fh = open(self.out_dir / (self.files[k] + ".partial"), "wb")
        self._fh.write(len(raw).to_bytes(8, "little"))
        self._fh.write(raw)
        self._cur = k

    def write(self, name: str, arr: np.ndarray) -> None:
        expected, k = self.order[self._pos]
        if name != expected:
            raise RuntimeError(f"internal: wrote {name}, expected {expected}")
        if k != self._cur:
            self._open(k)
        data = np.ascontiguousarray(arr).reshape(-1).view(np.uint8)  # native order; little-endian checked in convert()
        if data.size != self.sizes[name]:
            raise RuntimeError(f"internal: {name} has {data.size} bytes, planned {self.sizes[name]}")
        self._fh.write(data.data)
        self._pos += 1

    def finish(self) -> list[str]:
        if self._pos != len(self.order):
            raise RuntimeError("internal: not every planned tensor was written")
        if self._fh:
            self._fh.close()
        for f in self.files:
            os.replace(self.out_dir / (f + ".partial"), self.out_dir / f)
        if len(self.files) > 1:
            index = {"metadata": {"total_size": self.total},
                     "weight_map": {name: self.files[k] for name, k in self.order}}
            with open(self.out_dir / "model.safetensors.index.json", "w") as fh:
                json.dump(index, fh, indent=2, sort_keys=True)
                fh.write("\n")
        return self.files

    def abort(self) -> None:
        if self._fh:
            self._fh.close()
        for f in self.files:
            (self.out_dir / (f + ".partial")).unlink(missing_ok=True)


def _np_dtype(dtype: str):
    if dtype == "float32":
        return np.dtype(np.float32)
    import ml_dtypes

    return np.dtype(ml_dtypes.bfloat16)


def write_weights(reader: OrbaxReader, plan: Plan, out_dir: Path, dtype: str, max_shard_bytes: int) -> list[str]:
    writer = SafetensorsWriter(out_dir, [(t.name, t.shape) for t in plan.tensors], dtype, max_shard_bytes)
    target = _np_dtype(dtype)
    cache_name, cache = None, None
    try:
        for t in plan.tensors:
            if t.source != cache_name:
                cache = None  # drop the previous leaf before restoring the next
                info = plan.sources[t.source]
                log(f"reading {'/'.join(map(str, info.path))} {list(info.shape)} {info.dtype}")
                cache = reader.restore(info)
                cache_name = t.source
            arr = t.fn(cache)
            if tuple(arr.shape) != tuple(t.shape):
                raise RuntimeError(f"internal: {t.name} came out {arr.shape}, planned {t.shape}")
            if not np.issubdtype(arr.dtype, np.floating) and arr.dtype.name != "bfloat16":
                raise ConversionError(f"{t.source} has dtype {arr.dtype}, expected a float type")
            out = arr.astype(np.float32).astype(target) if arr.dtype != target else arr
            writer.write(t.name, out)
        return writer.finish()
    except BaseException:
        writer.abort()
        raise


# ----------------------------------------------------------------------------------------------------------------
# config.json
# ----------------------------------------------------------------------------------------------------------------
def make_config(d: dict, args) -> dict:
    text = {
        "model_type": "gemma",
        "vocab_size": d["vocab"],
        "hidden_size": d["width"],
        "intermediate_size": d["mlp"],
        "num_hidden_layers": d["depth"],
        "num_attention_heads": d["heads"],
        "num_key_value_heads": d["kv_heads"],
        "head_dim": d["head_dim"],
        "hidden_act": "gelu_pytorch_tanh",
        "hidden_activation": "gelu_pytorch_tanh",
        "rms_norm_eps": 1e-6,
        "rope_theta": 10000.0,
        "rope_parameters": {"rope_type": "default", "rope_theta": 10000.0},
        "max_position_embeddings": 8192,
        "attention_bias": False,
        "attention_dropout": 0.0,
        "initializer_range": 0.02,
        "tie_word_embeddings": True,
        "use_bidirectional_attention": True,
        "use_cache": True,
        "num_image_tokens": d["image_tokens"],
        "bos_token_id": BOS_ID,
        "eos_token_id": EOS_ID,
        "pad_token_id": PAD_ID,
    }
    vision = {
        "model_type": "siglip_vision_model",
        "hidden_size": d["vwidth"],
        "intermediate_size": d["vmlp"],
        "num_hidden_layers": d["vdepth"],
        "num_attention_heads": d["vheads"],
        "num_channels": d["channels"],
        "image_size": d["image_size"],
        "patch_size": d["patch"],
        "hidden_act": "gelu_pytorch_tanh",
        "layer_norm_eps": 1e-6,
        "attention_dropout": 0.0,
        "vision_use_head": False,
        "projection_dim": d["width"],
    }
    return {
        "architectures": ["PaliGemmaForConditionalGeneration"],
        "model_type": "paligemma",
        "dtype": args.dtype,
        "hidden_size": d["width"],
        "projection_dim": d["width"],
        "vocab_size": d["vocab"],
        "image_token_index": d["vocab"],
        "tie_word_embeddings": True,
        "bos_token_id": BOS_ID,
        "eos_token_id": EOS_ID,
        "pad_token_id": PAD_ID,
        "text_config": text,
        "vision_config": vision,
        "seeq": {
            "action_dim": d["action_dim"],
            "action_horizon": args.action_horizon,
            "camera_names": list(args.camera_names),
            "max_subtask_tokens": args.max_subtask_tokens,
            "max_task_tokens": args.max_task_tokens,
            "chunk_seconds": args.chunk_seconds,
            "norm_clip": args.norm_clip,
            "network": args.network,
            "subtask_conditioning": True,
            "demo": False,
        },
    }


# ----------------------------------------------------------------------------------------------------------------
# tokenizer.json
# ----------------------------------------------------------------------------------------------------------------
PROBES = ["pick up the red cup and place it in the bin ", "grasp the left corner", "\n", "fold  the towel\n",
          "Hang the shirt on rack #3, then seal 12 lids.", " leading space", "tab\tseparated", "naïve café ✓ 你好"]


def convert_tokenizer(src: Path, dst: Path) -> None:
    if not src.is_file():
        raise ConversionError(f"--tokenizer {src}: no such file")
    if src.suffix == ".json":
        from tokenizers import Tokenizer

        try:
            tok = Tokenizer.from_file(str(src))
        except Exception as e:
            raise ConversionError(f"--tokenizer {src}: not a tokenizers JSON file ({e})") from e
        _check_special_ids(src, lambda t: tok.token_to_id(t), tok.encode("\n", add_special_tokens=False).ids)
        shutil.copyfile(src, dst)
        return
    if src.suffix != ".model":
        raise ConversionError(f"--tokenizer {src}: expected a SentencePiece .model or a tokenizer.json")
    import sentencepiece as spm

    try:
        sp = spm.SentencePieceProcessor(model_file=str(src))
    except Exception as e:
        raise ConversionError(f"--tokenizer {src}: not a SentencePiece model ({e})") from e
    ids = {"pad": sp.pad_id(), "eos": sp.eos_id(), "bos": sp.bos_id()}
    if ids != {"pad": PAD_ID, "eos": EOS_ID, "bos": BOS_ID}:
        raise ConversionError(f"--tokenizer {src}: special ids {ids}, the PaliGemma tokenizer has pad=0 eos=1 bos=2")
    pieces = {sp.id_to_piece(i) for i in range(sp.get_piece_size())}
    from transformers import GemmaTokenizer  # transformers' SentencePiece -> tokenizers conversion for Gemma

    with tempfile.TemporaryDirectory() as tmp:
        shutil.copyfile(src, Path(tmp) / "tokenizer.model")
        kw = {} if "<mask>" in pieces else {"mask_token": None}  # do not invent a <mask> the model lacks
        hf = GemmaTokenizer.from_pretrained(tmp, **kw)
        hf.save_pretrained(Path(tmp) / "out")
        from tokenizers import Tokenizer

        tok = Tokenizer.from_file(str(Path(tmp) / "out" / "tokenizer.json"))
        n = sp.get_piece_size()
        extra = [t for t, i in tok.get_vocab(with_added_tokens=True).items() if i >= n]
        if extra:
            raise ConversionError(f"tokenizer conversion added tokens beyond the SentencePiece vocabulary: {extra[:10]}")
        for probe in PROBES:
            a, b = sp.encode(probe), tok.encode(probe, add_special_tokens=False).ids
            if a != b:
                raise ConversionError(f"tokenizer conversion check failed on {probe!r}: sentencepiece {a}, converted {b}")
        _check_special_ids(src, lambda t: tok.token_to_id(t), tok.encode("\n", add_special_tokens=False).ids)
        shutil.copyfile(Path(tmp) / "out" / "tokenizer.json", dst)


def _check_special_ids(src, token_to_id, newline_ids) -> None:
    got = {t: token_to_id(t) for t in ("<pad>", "<eos>", "<bos>")}
    if got != {"<pad>": PAD_ID, "<eos>": EOS_ID, "<bos>": BOS_ID}:
        raise ConversionError(f"--tokenizer {src}: special token ids {got}, expected <pad>=0 <eos>=1 <bos>=2")
    if len(newline_ids) != 1:
        raise ConversionError(f"--tokenizer {src}: '\\n' encodes to {newline_ids}, expected a single token")


# ----------------------------------------------------------------------------------------------------------------
# norm_stats.json
# ----------------------------------------------------------------------------------------------------------------
def _vector(v, what: str, action_dim: int, horizon: int) -> list:
    """A quantile table: [action_dim] numbers, or per step [steps][action_dim] (openpi's `action_diff`), cut to
    the action horizon."""
    a = np.asarray(v, dtype=np.float64) if v is not None else None
    if a is None or a.ndim not in (1, 2):
        shape = None if a is None else list(a.shape)
        raise ConversionError(f"{what}: expected [{action_dim}] or [steps, {action_dim}] numbers, got shape {shape}")
    if a.shape[-1] != action_dim:
        raise ConversionError(f"{what}: has {a.shape[-1]} values per row, the checkpoint's action_dim is {action_dim}")
    if a.ndim == 2 and a.shape[0] < horizon:
        raise ConversionError(f"{what}: per-timestep statistics have {a.shape[0]} steps, the action horizon is {horizon}")
    if not np.all(np.isfinite(a)):
        raise ConversionError(f"{what}: not all values are finite")
    if a.ndim == 2:
        return [[float(x) for x in row] for row in a[:horizon]]
    return [float(x) for x in a]


def load_norm_stats(specs: list[str], action_dim: int, horizon: int, norm_key: str) -> dict:
    out: dict = {}
    for spec in specs:
        emb, sep, path = spec.partition("=")
        if not sep:
            emb, path = "", spec
        p = Path(path)
        try:
            data = json.loads(p.read_text())
        except (OSError, ValueError) as e:
            raise ConversionError(f"--norm-stats {spec}: cannot read JSON ({e})") from e
        if not isinstance(data, dict):
            raise ConversionError(f"--norm-stats {spec}: expected a JSON object")
        if "norm_stats" in data:  # openpi: {"norm_stats": {"actions": {mean, std, q01, q99}, ...}}
            if not emb:
                raise ConversionError(f"--norm-stats {spec}: an openpi norm_stats.json needs EMBODIMENT=PATH")
            ns = data["norm_stats"]
            key = norm_key if norm_key != "auto" else "actions"
            if key not in ns:
                raise ConversionError(f"--norm-stats {spec}: no '{key}' entry; found {sorted(ns)}")
            if norm_key == "auto" and "action_diff" in ns:
                log(f"note: {p} also has 'action_diff' statistics; using '{key}' (choose with --norm-key)")
            entries = {emb: ns[key]}
        else:  # seeq-serve: {"<embodiment>": {"actions": {q01, q99}}}
            if emb:
                if emb not in data:
                    raise ConversionError(f"--norm-stats {spec}: no embodiment '{emb}'; found {sorted(data)}")
                entries = {emb: data[emb].get("actions") if isinstance(data[emb], dict) else None}
            else:
                entries = {k: (v.get("actions") if isinstance(v, dict) else None) for k, v in data.items()}
        for name, stats in entries.items():
            if not isinstance(stats, dict) or "q01" not in stats or "q99" not in stats:
                raise ConversionError(f"--norm-stats {spec}: embodiment '{name}' has no actions.q01 / actions.q99")
            q01 = _vector(stats["q01"], f"--norm-stats {spec}: {name} q01", action_dim, horizon)
            q99 = _vector(stats["q99"], f"--norm-stats {spec}: {name} q99", action_dim, horizon)
            if np.shape(q01) != np.shape(q99):
                raise ConversionError(f"--norm-stats {spec}: {name} q01 and q99 have different shapes")
            if name in out:
                raise ConversionError(f"--norm-stats: embodiment '{name}' given twice")
            out[name] = {"actions": {"q01": q01, "q99": q99}}
    if not out:
        raise ConversionError("--norm-stats: no embodiment statistics given")
    return out


# ----------------------------------------------------------------------------------------------------------------
# CLI
# ----------------------------------------------------------------------------------------------------------------
def parse_args(argv):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--orbax", required=True, type=Path, help="Orbax checkpoint (the params item, or a directory holding params/)")
    ap.add_argument("--tokenizer", required=True, type=Path, help="PaliGemma SentencePiece .model, or a tokenizer.json")
    ap.add_argument("--norm-stats", required=True, action="append", metavar="EMBODIMENT=PATH",
                    help="openpi norm_stats.json for EMBODIMENT, or a seeq-serve norm_stats.json (PATH alone: all its embodiments); repeatable")
    ap.add_argument("--out", required=True, type=Path, help="output checkpoint directory (must be empty or absent)")
    ap.add_argument("--network", choices=sorted(NETWORKS), default="target", help="which network to convert (default: target)")
    ap.add_argument("--dtype", choices=sorted(ST_DTYPES), default="float32")
    ap.add_argument("--max-shard-gb", type=float, default=5.0, help="shard model.safetensors above this size (GB, 1e9 bytes)")
    ap.add_argument("--action-horizon", type=int, default=50, help="H; not in the weights (50 pretraining, 60 downstream)")
    ap.add_argument("--camera-names", type=lambda s: [c for c in s.split(",") if c], default=list(CAMERAS))
    ap.add_argument("--max-subtask-tokens", type=int, default=16)
    ap.add_argument("--max-task-tokens", type=int, default=128)
    ap.add_argument("--chunk-seconds", type=float, default=1.0)
    ap.add_argument("--norm-clip", type=float, default=1.25)
    ap.add_argument("--norm-key", default="auto", help="which openpi norm_stats entry holds the action statistics (default: actions)")
    ap.add_argument("--allow-unknown", action="store_true", help="convert even if the network holds leaves this tool does not know")
    ap.add_argument("--overwrite", action="store_true", help="allow a non-empty --out")
    args = ap.parse_args(argv)
    if args.action_horizon <= 0 or args.max_shard_gb <= 0:
        ap.error("--action-horizon and --max-shard-gb must be positive")
    if not args.camera_names:
        ap.error("--camera-names must name at least one camera")
    return args


def convert(args) -> Path:
    out: Path = args.out
    if sys.byteorder != "little":
        raise ConversionError("safetensors data is little-endian; run this converter on a little-endian machine")
    if out.exists() and any(out.iterdir()) and not args.overwrite:
        raise ConversionError(f"--out {out} is not empty (pass --overwrite)")
    item = locate_orbax_item(args.orbax)
    log(f"orbax checkpoint: {item}")
    reader = OrbaxReader(item)
    try:
        net, head, where = select_network(reader.leaves, args.network)
        log(f"network '{args.network}': {where[0]} ({len(net)} leaves), head: {where[1]}")
        plan = build_plan(net, head, where, args.allow_unknown)
        d = plan.dims
        log("dims: " + ", ".join(f"{k}={v}" for k, v in d.items()))
        norm = load_norm_stats(args.norm_stats, d["action_dim"], args.action_horizon, args.norm_key)
        out.mkdir(parents=True, exist_ok=True)
        for stale in list(out.glob("model*.safetensors")) + list(out.glob("model.safetensors.index.json")):
            stale.unlink()
        convert_tokenizer(args.tokenizer, out / "tokenizer.json")
        files = write_weights(reader, plan, out, args.dtype, int(args.max_shard_gb * 1e9))
    finally:
        reader.close()
    with open(out / "norm_stats.json", "w") as fh:
        json.dump(norm, fh, indent=2)
        fh.write("\n")
    with open(out / "config.json", "w") as fh:
        json.dump(make_config(d, args), fh, indent=2)
        fh.write("\n")
    log(f"wrote {out}: {', '.join(files)}, config.json, tokenizer.json, norm_stats.json ({len(plan.tensors)} tensors)")
    return out


def main(argv=None) -> int:
    args = parse_args(argv)
    try:
        convert(args)
    except ConversionError as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
