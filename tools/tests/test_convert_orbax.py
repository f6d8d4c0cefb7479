"""Tests of tools/convert_orbax.py (the SeeQ-3B Orbax -> seeq-serve safetensors converter).

A tiny Orbax checkpoint with the same tree as SeeQ-3B (`params/critic/params/{q_network,target_q_network,q_head,
target_q_head}/...`, NNX `/value` leaves, a `state_proj`) is written here with orbax itself. Its weights are the
parity fixture's (tests/fixtures/parity/checkpoint, HF names), mapped into the openpi layout by an inverse mapping
written independently of the converter and checked numerically against the computations openpi's modules do
(gemma.py einsums, siglip.py flax Dense/DenseGeneral/Conv) and transformers' modules do (Linear, Conv2d, views).

Run: .venv-test/bin/python -m pytest tools/tests      (the Rust test needs `cargo build` first; set SEEQ_BIN to
use another binary).
"""

from __future__ import annotations

import io
import json
import math
import os
import struct
import subprocess
import sys
import zlib
from pathlib import Path

os.environ.setdefault("JAX_PLATFORMS", "cpu")

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[2]
CONVERTER = REPO / "tools" / "convert_orbax.py"
FIXTURE = REPO / "tests" / "fixtures" / "parity" / "checkpoint"
SEEQ_BIN = Path(os.environ.get("SEEQ_BIN", str(REPO / "target" / "debug" / "seeq")))
CAMERAS = ["base_0_rgb", "left_wrist_0_rgb", "right_wrist_0_rgb"]
HORIZON = 8  # the fixture's action horizon (not inferable from weights: passed with --action-horizon)


# ----------------------------------------------------------------------------------------------------------------
# Reading checkpoints
# ----------------------------------------------------------------------------------------------------------------
def canonical(name: str) -> str | None:
    """Layout-free tensor name: the hub, transformers-5 and mixed layouts all map to one name."""
    for prefix, new in (
        ("model.vision_tower.vision_model.", "vision."),
        ("model.vision_tower.", "vision."),
        ("vision_tower.vision_model.", "vision."),
        ("vision_tower.", "vision."),
        ("model.multi_modal_projector.", "proj."),
        ("multi_modal_projector.", "proj."),
        ("model.language_model.", "lm."),
        ("language_model.model.", "lm."),
        ("seeq.", "seeq."),
    ):
        if name.startswith(prefix):
            return new + name[len(prefix):]
    if name.endswith("lm_head.weight"):
        return None  # tied to embed_tokens; ignored by seeq-serve
    raise AssertionError(f"unexpected tensor name {name!r}")


def read_safetensors(path: Path) -> dict[str, np.ndarray]:
    """Minimal reader (F32 and BF16) so bfloat16 output can be checked; F32 files are also read with safetensors."""
    import ml_dtypes

    raw = path.read_bytes()
    n = int.from_bytes(raw[:8], "little")
    header = json.loads(raw[8 : 8 + n])
    base = 8 + n
    out = {}
    spans = []
    for name, info in header.items():
        if name == "__metadata__":
            continue
        dt = {"F32": np.float32, "BF16": ml_dtypes.bfloat16}[info["dtype"]]
        a, b = info["data_offsets"]
        spans.append((a, b))
        out[name] = np.frombuffer(raw[base + a : base + b], dtype=dt).reshape(info["shape"])
    spans.sort()
    assert spans[0][0] == 0 and all(x[1] == y[0] for x, y in zip(spans, spans[1:])) and spans[-1][1] == len(raw) - base
    return out


def load_checkpoint(ckpt: Path) -> tuple[dict[str, np.ndarray], dict[str, str]]:
    """{canonical name: array}, {canonical name: stored name}."""
    from safetensors import safe_open

    index = ckpt / "model.safetensors.index.json"
    files = sorted(set(json.loads(index.read_text())["weight_map"].values())) if index.exists() else ["model.safetensors"]
    tensors, names = {}, {}
    for f in files:
        header_dtype = json.loads((ckpt / f).read_bytes()[8 : 8 + int.from_bytes((ckpt / f).read_bytes()[:8], "little")])
        if any(v.get("dtype") == "BF16" for k, v in header_dtype.items() if k != "__metadata__"):
            stored = read_safetensors(ckpt / f)
        else:
            with safe_open(str(ckpt / f), framework="numpy") as fh:
                stored = {k: fh.get_tensor(k) for k in fh.keys()}
        for k, v in stored.items():
            c = canonical(k)
            if c is None:
                continue
            assert c not in tensors, f"{k} twice"
            tensors[c], names[c] = v, k
    return tensors, names


# ----------------------------------------------------------------------------------------------------------------
# The inverse mapping: HF (fixture) -> openpi tree, checked against openpi's and transformers' semantics
# ----------------------------------------------------------------------------------------------------------------
def dims_of(cfg: dict, hf: dict) -> dict:
    t, v = cfg["text_config"], cfg["vision_config"]
    d = dict(
        V=hf["lm.embed_tokens.weight"].shape[0], D=t["hidden_size"], N=t["num_attention_heads"],
        K=t["num_key_value_heads"], H=t["head_dim"], F=t["intermediate_size"], L=t["num_hidden_layers"],
        W=v["hidden_size"], nh=v["num_attention_heads"], M=v["intermediate_size"], Lv=v["num_hidden_layers"],
        P=v["patch_size"], S=v["image_size"], C=v.get("num_channels", 3), A=hf["seeq.action_proj.weight"].shape[1],
    )
    d["hd"] = d["W"] // d["nh"]
    d["T"] = (d["S"] // d["P"]) ** 2
    return d


def openpi_shapes(d: dict) -> dict[str, tuple]:
    """Leaf shapes by openpi's module definitions (gemma.py Config/Attention/FeedForward/RMSNorm/Embedder, siglip.py
    _Module with scan=True, pool_type='none', num_classes=width) and the SeeQ network (paligemma.py, heads.py)."""
    L, Lv = d["L"], d["Lv"]
    g = "PaliGemma/llm/"
    e = "PaliGemma/img/Transformer/encoderblock/"
    s = {
        g + "embedder/input_embedding": (d["V"], d["D"]),
        g + "layers/attn/q_einsum/w": (L, d["N"], d["D"], d["H"]),
        g + "layers/attn/kv_einsum/w": (L, 2, d["K"], d["D"], d["H"]),
        g + "layers/attn/attn_vec_einsum/w": (L, d["N"], d["H"], d["D"]),
        g + "layers/mlp/gating_einsum": (L, 2, d["D"], d["F"]),
        g + "layers/mlp/linear": (L, d["F"], d["D"]),
        g + "layers/pre_attention_norm/scale": (L, d["D"]),
        g + "layers/pre_ffw_norm/scale": (L, d["D"]),
        g + "final_norm/scale": (d["D"],),
        "PaliGemma/img/embedding/kernel": (d["P"], d["P"], d["C"], d["W"]),
        "PaliGemma/img/embedding/bias": (d["W"],),
        "PaliGemma/img/pos_embedding": (1, d["T"], d["W"]),
        "PaliGemma/img/Transformer/encoder_norm/scale": (d["W"],),
        "PaliGemma/img/Transformer/encoder_norm/bias": (d["W"],),
        "PaliGemma/img/head/kernel": (d["W"], d["D"]),
        "PaliGemma/img/head/bias": (d["D"],),
        "cls_token": (1, 1, d["D"]),
        "action_proj/kernel": (d["A"], d["D"]),
        "action_proj/bias": (d["D"],),
        "state_proj/kernel": (d["A"], d["D"]),
        "state_proj/bias": (d["D"],),
    }
    for j in (0, 1):
        s[e + f"LayerNorm_{j}/scale"] = (Lv, d["W"])
        s[e + f"LayerNorm_{j}/bias"] = (Lv, d["W"])
    for m in ("query", "key", "value"):
        s[e + f"MultiHeadDotProductAttention_0/{m}/kernel"] = (Lv, d["W"], d["nh"], d["hd"])
        s[e + f"MultiHeadDotProductAttention_0/{m}/bias"] = (Lv, d["nh"], d["hd"])
    s[e + "MultiHeadDotProductAttention_0/out/kernel"] = (Lv, d["nh"], d["hd"], d["W"])
    s[e + "MultiHeadDotProductAttention_0/out/bias"] = (Lv, d["W"])
    s[e + "MlpBlock_0/Dense_0/kernel"] = (Lv, d["W"], d["M"])
    s[e + "MlpBlock_0/Dense_0/bias"] = (Lv, d["M"])
    s[e + "MlpBlock_0/Dense_1/kernel"] = (Lv, d["M"], d["W"])
    s[e + "MlpBlock_0/Dense_1/bias"] = (Lv, d["W"])
    return s


def flatten(tree: dict, prefix: str = "") -> dict[str, np.ndarray]:
    out = {}
    for k, v in tree.items():
        if isinstance(v, dict):
            out.update(flatten(v, f"{prefix}{k}/"))
        else:
            out[prefix + k] = v
    return out


def to_openpi(hf: dict, d: dict, rng: np.random.Generator) -> tuple[dict, dict]:
    """(network tree, head tree) in openpi naming, from HF tensors."""
    N, K, H, D, L = d["N"], d["K"], d["H"], d["D"], d["L"]
    W, nh, hd, Lv = d["W"], d["nh"], d["hd"], d["Lv"]

    def lm(i, k):
        return hf[f"lm.layers.{i}.{k}"]

    def vb(i, k):
        return hf[f"vision.encoder.layers.{i}.{k}"]

    def heads_out(w, n):  # torch [n*h, D] -> openpi [n, D, h]
        return w.reshape(n, H, D).transpose(0, 2, 1)

    llm = {
        "embedder": {"input_embedding": hf["lm.embed_tokens.weight"]},
        "layers": {
            "attn": {
                "q_einsum": {"w": np.stack([heads_out(lm(i, "self_attn.q_proj.weight"), N) for i in range(L)])},
                "kv_einsum": {"w": np.stack([np.stack([heads_out(lm(i, f"self_attn.{p}_proj.weight"), K) for p in "kv"])
                                             for i in range(L)])},
                "attn_vec_einsum": {"w": np.stack([lm(i, "self_attn.o_proj.weight").T.reshape(N, H, D) for i in range(L)])},
            },
            "mlp": {
                "gating_einsum": np.stack([np.stack([lm(i, "mlp.gate_proj.weight").T, lm(i, "mlp.up_proj.weight").T])
                                           for i in range(L)]),
                "linear": np.stack([lm(i, "mlp.down_proj.weight").T for i in range(L)]),
            },
            "pre_attention_norm": {"scale": np.stack([lm(i, "input_layernorm.weight") for i in range(L)])},
            "pre_ffw_norm": {"scale": np.stack([lm(i, "post_attention_layernorm.weight") for i in range(L)])},
        },
        "final_norm": {"scale": hf["lm.norm.weight"]},
    }
    block = {
        "LayerNorm_0": {"scale": np.stack([vb(i, "layer_norm1.weight") for i in range(Lv)]),
                        "bias": np.stack([vb(i, "layer_norm1.bias") for i in range(Lv)])},
        "LayerNorm_1": {"scale": np.stack([vb(i, "layer_norm2.weight") for i in range(Lv)]),
                        "bias": np.stack([vb(i, "layer_norm2.bias") for i in range(Lv)])},
        "MultiHeadDotProductAttention_0": {
            m: {"kernel": np.stack([vb(i, f"self_attn.{p}.weight").T.reshape(W, nh, hd) for i in range(Lv)]),
                "bias": np.stack([vb(i, f"self_attn.{p}.bias").reshape(nh, hd) for i in range(Lv)])}
            for m, p in (("query", "q_proj"), ("key", "k_proj"), ("value", "v_proj"))
        },
        "MlpBlock_0": {
            "Dense_0": {"kernel": np.stack([vb(i, "mlp.fc1.weight").T for i in range(Lv)]),
                        "bias": np.stack([vb(i, "mlp.fc1.bias") for i in range(Lv)])},
            "Dense_1": {"kernel": np.stack([vb(i, "mlp.fc2.weight").T for i in range(Lv)]),
                        "bias": np.stack([vb(i, "mlp.fc2.bias") for i in range(Lv)])},
        },
    }
    block["MultiHeadDotProductAttention_0"]["out"] = {
        "kernel": np.stack([vb(i, "self_attn.out_proj.weight").T.reshape(nh, hd, W) for i in range(Lv)]),
        "bias": np.stack([vb(i, "self_attn.out_proj.bias") for i in range(Lv)]),
    }
    img = {
        "embedding": {"kernel": hf["vision.embeddings.patch_embedding.weight"].transpose(2, 3, 1, 0),
                      "bias": hf["vision.embeddings.patch_embedding.bias"]},
        "pos_embedding": hf["vision.embeddings.position_embedding.weight"][None],
        "Transformer": {"encoderblock": block,
                        "encoder_norm": {"scale": hf["vision.post_layernorm.weight"], "bias": hf["vision.post_layernorm.bias"]}},
        "head": {"kernel": hf["proj.linear.weight"].T, "bias": hf["proj.linear.bias"]},
    }
    net = {
        "PaliGemma": {"llm": llm, "img": img},
        "cls_token": hf["seeq.value_token"].reshape(1, 1, D),
        "action_proj": {"kernel": hf["seeq.action_proj.weight"].T, "bias": hf["seeq.action_proj.bias"]},
        "state_proj": {"kernel": rng.normal(size=(d["A"], D)).astype(np.float32), "bias": np.zeros(D, np.float32)},
    }
    head = {"linear": {"kernel": hf["seeq.q_head.weight"].T, "bias": hf["seeq.q_head.bias"]}}
    return _copy(net), _copy(head)


def _copy(tree):
    return {k: _copy(v) if isinstance(v, dict) else np.ascontiguousarray(v, dtype=np.float32) for k, v in tree.items()}


def gelu_tanh(x):
    return 0.5 * x * (1.0 + np.tanh(math.sqrt(2.0 / math.pi) * (x + 0.044715 * x**3)))


def check_openpi_semantics(net: dict, hf: dict, d: dict, rng: np.random.Generator) -> None:
    """The openpi tree computes what the HF modules compute: each openpi op as written in gemma.py / siglip.py
    (einsums, flax Dense / DenseGeneral / Conv) against the transformers op (Linear y = x W^T + b, head views)."""
    f = {k: v.astype(np.float64) for k, v in flatten(net).items()}
    h = {k: v.astype(np.float64) for k, v in hf.items()}
    N, K, H, D, F = d["N"], d["K"], d["H"], d["D"], d["F"]
    W, nh, hd, M, P = d["W"], d["nh"], d["hd"], d["M"], d["P"]
    T = 5
    g, e = "PaliGemma/llm/layers/", "PaliGemma/img/Transformer/encoderblock/"
    for i in range(d["L"]):
        x = rng.normal(size=(T, D))
        # Attention: q = einsum("BTD,NDH->BTNH"); k, v = einsum("BSD,2KDH->2BSKH"); HF: q_proj(x).view(T, N, H)
        q = np.einsum("td,ndh->tnh", x, f[g + "attn/q_einsum/w"][i])
        np.testing.assert_allclose(q, (x @ h[f"lm.layers.{i}.self_attn.q_proj.weight"].T).reshape(T, N, H), atol=1e-12)
        k, v = np.einsum("sd,ckdh->cskh", x, f[g + "attn/kv_einsum/w"][i])
        np.testing.assert_allclose(k, (x @ h[f"lm.layers.{i}.self_attn.k_proj.weight"].T).reshape(T, K, H), atol=1e-12)
        np.testing.assert_allclose(v, (x @ h[f"lm.layers.{i}.self_attn.v_proj.weight"].T).reshape(T, K, H), atol=1e-12)
        # out = einsum("BTNH,NHD->BTD"); HF: o_proj(attn.reshape(T, N*H))
        enc = rng.normal(size=(T, N, H))
        np.testing.assert_allclose(np.einsum("tnh,nhd->td", enc, f[g + "attn/attn_vec_einsum/w"][i]),
                                   enc.reshape(T, N * H) @ h[f"lm.layers.{i}.self_attn.o_proj.weight"].T, atol=1e-12)
        # FeedForward: gelu(x @ w_gating[0]) * (x @ w_gating[1]) @ w_linear; HF: down(act(gate(x)) * up(x))
        wg, wl = f[g + "mlp/gating_einsum"][i], f[g + "mlp/linear"][i]
        ours = (gelu_tanh(x @ wg[0]) * (x @ wg[1])) @ wl
        theirs = (gelu_tanh(x @ h[f"lm.layers.{i}.mlp.gate_proj.weight"].T) * (x @ h[f"lm.layers.{i}.mlp.up_proj.weight"].T)) \
            @ h[f"lm.layers.{i}.mlp.down_proj.weight"].T
        np.testing.assert_allclose(ours, theirs, atol=1e-10)
        assert wg.shape == (2, D, F)
    for i in range(d["Lv"]):
        x = rng.normal(size=(T, W))
        att = e + "MultiHeadDotProductAttention_0/"
        for m, p in (("query", "q_proj"), ("key", "k_proj"), ("value", "v_proj")):
            # flax DenseGeneral(features=(heads, head_dim)): einsum over the last input axis
            ours = np.einsum("tw,wnh->tnh", x, f[att + f"{m}/kernel"][i]) + f[att + f"{m}/bias"][i]
            theirs = (x @ h[f"vision.encoder.layers.{i}.self_attn.{p}.weight"].T + h[f"vision.encoder.layers.{i}.self_attn.{p}.bias"])
            np.testing.assert_allclose(ours, theirs.reshape(T, nh, hd), atol=1e-12)
        enc = rng.normal(size=(T, nh, hd))
        # flax DenseGeneral(axis=(-2, -1)) for the output projection
        ours = np.einsum("tnh,nhw->tw", enc, f[att + "out/kernel"][i]) + f[att + "out/bias"][i]
        theirs = enc.reshape(T, nh * hd) @ h[f"vision.encoder.layers.{i}.self_attn.out_proj.weight"].T \
            + h[f"vision.encoder.layers.{i}.self_attn.out_proj.bias"]
        np.testing.assert_allclose(ours, theirs, atol=1e-12)
        # MlpBlock: Dense(mlp) -> gelu -> Dense(width); flax Dense y = x @ kernel + bias
        ours = gelu_tanh(x @ f[e + "MlpBlock_0/Dense_0/kernel"][i] + f[e + "MlpBlock_0/Dense_0/bias"][i]) \
            @ f[e + "MlpBlock_0/Dense_1/kernel"][i] + f[e + "MlpBlock_0/Dense_1/bias"][i]
        theirs = gelu_tanh(x @ h[f"vision.encoder.layers.{i}.mlp.fc1.weight"].T + h[f"vision.encoder.layers.{i}.mlp.fc1.bias"]) \
            @ h[f"vision.encoder.layers.{i}.mlp.fc2.weight"].T + h[f"vision.encoder.layers.{i}.mlp.fc2.bias"]
        np.testing.assert_allclose(ours, theirs, atol=1e-10)
        assert f[e + "MlpBlock_0/Dense_0/kernel"][i].shape == (W, M)
    # Patch embedding: flax nn.Conv (NHWC image, HWIO kernel, stride = patch, VALID) then reshape [n, h*w, c];
    # HF Conv2d (NCHW, OIHW) then flatten(2).transpose(1, 2).
    S = d["S"]
    img = rng.normal(size=(S, S, d["C"]))
    side = S // P
    patches = img.reshape(side, P, side, P, d["C"]).transpose(0, 2, 1, 3, 4)  # [py, px, dy, dx, c]
    ours = np.einsum("yxabc,abco->yxo", patches, f["PaliGemma/img/embedding/kernel"]).reshape(side * side, W) \
        + f["PaliGemma/img/embedding/bias"]
    wt = h["vision.embeddings.patch_embedding.weight"]  # [o, c, dy, dx]
    theirs = np.einsum("ocab,yxabc->yxo", wt, patches).reshape(side * side, W) + h["vision.embeddings.patch_embedding.bias"]
    np.testing.assert_allclose(ours, theirs, atol=1e-10)
    np.testing.assert_array_equal(f["PaliGemma/img/pos_embedding"][0], h["vision.embeddings.position_embedding.weight"])
    # Projector (siglip head Dense), action_proj (nnx.Linear), q_head (RegressionHead nnx.Linear): y = x @ kernel + b
    x = rng.normal(size=(T, W))
    np.testing.assert_allclose(x @ f["PaliGemma/img/head/kernel"] + f["PaliGemma/img/head/bias"],
                               x @ h["proj.linear.weight"].T + h["proj.linear.bias"], atol=1e-12)
    a = rng.normal(size=(T, d["A"]))
    np.testing.assert_allclose(a @ f["action_proj/kernel"] + f["action_proj/bias"],
                               a @ h["seeq.action_proj.weight"].T + h["seeq.action_proj.bias"], atol=1e-12)


# ----------------------------------------------------------------------------------------------------------------
# Writing the tiny Orbax checkpoint
# ----------------------------------------------------------------------------------------------------------------
def nnx_values(tree: dict) -> dict:
    """NNX state: every leaf is {'value': array} (jax arrays, as the training code saves them)."""
    import jax.numpy as jnp

    return {k: nnx_values(v) if isinstance(v, dict) else {"value": jnp.asarray(v)} for k, v in tree.items()}


def save_orbax(item_dir: Path, critic: dict) -> None:
    import orbax.checkpoint as ocp

    with ocp.PyTreeCheckpointer() as ck:
        ck.save(item_dir.resolve(), {"params": {"critic": {"params": nnx_values(critic)}}})


def perturb_online(net: dict, head: dict) -> tuple[dict, dict]:
    """The online network: the fixture with perturbed heads (and a backbone and a vision leaf)."""
    net, head = _deepcopy(net), _deepcopy(head)
    head["linear"]["bias"] = head["linear"]["bias"] + np.float32(0.75)
    head["linear"]["kernel"] = head["linear"]["kernel"] * np.float32(1.5)
    net["cls_token"] = net["cls_token"] + np.float32(0.25)
    net["PaliGemma"]["llm"]["final_norm"]["scale"] = net["PaliGemma"]["llm"]["final_norm"]["scale"] + np.float32(0.1)
    net["PaliGemma"]["img"]["head"]["bias"] = net["PaliGemma"]["img"]["head"]["bias"] + np.float32(0.05)
    return net, head


def _deepcopy(tree):
    return {k: _deepcopy(v) if isinstance(v, dict) else v.copy() for k, v in tree.items()}


class Tiny:
    pass


@pytest.fixture(scope="session")
def tiny(tmp_path_factory) -> Tiny:
    if not (FIXTURE / "model.safetensors").exists():
        pytest.fail(f"parity fixture checkpoint missing at {FIXTURE} (tests/fixtures/make_parity_fixture.py writes it)")
    t = Tiny()
    t.root = tmp_path_factory.mktemp("orbax")
    t.cfg = json.loads((FIXTURE / "config.json").read_text())
    t.hf, t.hf_names = load_checkpoint(FIXTURE)
    t.d = dims_of(t.cfg, t.hf)
    d = t.d
    # the dims that must differ for a wrong transpose to fail
    for group in ((d["D"], d["F"], d["N"] * d["H"], d["H"], d["V"]), (d["W"], d["M"], d["T"], d["P"])):
        assert len(set(group)) == len(group), f"fixture dims are not distinct: {group}"
    rng = np.random.default_rng(1234)
    t.target_net, t.target_head = to_openpi(t.hf, d, rng)
    assert {k: v.shape for k, v in flatten(t.target_net).items()} == openpi_shapes(d)
    assert {k: v.shape for k, v in flatten(t.target_head).items()} == {"linear/kernel": (d["D"], 1), "linear/bias": (1,)}
    check_openpi_semantics(t.target_net, t.hf, d, rng)
    t.online_net, t.online_head = perturb_online(t.target_net, t.target_head)

    # A hub-like repo: <repo>/params is the Orbax params item.
    t.repo = t.root / "SeeQ-tiny"
    t.repo.mkdir()
    t.critic = {"q_network": t.online_net, "target_q_network": t.target_net,
                "q_head": t.online_head, "target_q_head": t.target_head}
    save_orbax(t.repo / "params", t.critic)

    # openpi-format norm stats for aloha_eef (plus the other openpi entries), the fixture file for galaxea_r1.
    ns = json.loads((FIXTURE / "norm_stats.json").read_text())
    t.norm_stats = ns
    q01 = ns["aloha_eef"]["actions"]["q01"]
    q99 = ns["aloha_eef"]["actions"]["q99"]
    openpi = {"norm_stats": {
        "state": {"mean": [0.0] * 14, "std": [1.0] * 14, "q01": [-1.0] * 14, "q99": [1.0] * 14},
        "actions": {"mean": [(a + b) / 2 for a, b in zip(q01, q99)], "std": [b - a for a, b in zip(q01, q99)],
                    "q01": q01, "q99": q99},
    }}
    t.openpi_norm = t.root / "openpi_norm_stats.json"
    t.openpi_norm.write_text(json.dumps(openpi))
    return t


def run_converter(*args, check: bool = True) -> subprocess.CompletedProcess:
    r = subprocess.run([sys.executable, str(CONVERTER), *map(str, args)], capture_output=True, text=True, timeout=600)
    if check and r.returncode != 0:
        raise AssertionError(f"converter failed ({r.returncode}):\n{r.stderr}")
    return r


def convert_args(t: Tiny, out: Path, *extra) -> list:
    return ["--orbax", t.repo, "--tokenizer", FIXTURE / "tokenizer.json",
            "--norm-stats", f"aloha_eef={t.openpi_norm}", "--norm-stats", f"galaxea_r1={FIXTURE / 'norm_stats.json'}",
            "--action-horizon", HORIZON, "--out", out, *extra]


@pytest.fixture(scope="session")
def converted_target(tiny) -> Path:
    out = tiny.root / "out-target"
    run_converter(*convert_args(tiny, out))  # --network defaults to target
    return out


@pytest.fixture(scope="session")
def converted_online(tiny) -> Path:
    out = tiny.root / "out-online"
    args = convert_args(tiny, out, "--network", "online")
    args[args.index("--orbax") + 1] = tiny.repo / "params"  # the params item itself also works
    run_converter(*args)
    return out


# ----------------------------------------------------------------------------------------------------------------
# 1. the tiny checkpoint has SeeQ-3B's tree
# ----------------------------------------------------------------------------------------------------------------
def test_tiny_checkpoint_has_the_seeq3b_tree(tiny):
    import orbax.checkpoint as ocp

    with ocp.PyTreeCheckpointer() as ck:
        tree = ck.metadata((tiny.repo / "params").resolve()).item_metadata.tree
    assert list(tree) == ["params"] and list(tree["params"]) == ["critic"] and list(tree["params"]["critic"]) == ["params"]
    critic = tree["params"]["critic"]["params"]
    assert sorted(critic) == ["q_head", "q_network", "target_q_head", "target_q_network"]
    for net in ("q_network", "target_q_network"):
        flat = flatten(critic[net])
        assert all(k.endswith("/value") for k in flat)
        shapes = {k[: -len("/value")]: tuple(v.shape) for k, v in flat.items()}
        assert shapes == openpi_shapes(tiny.d)
    assert tuple(critic["target_q_head"]["linear"]["kernel"]["value"].shape) == (tiny.d["D"], 1)


# ----------------------------------------------------------------------------------------------------------------
# 2. conversion: every tensor equals the fixture tensor it came from
# ----------------------------------------------------------------------------------------------------------------
def test_target_conversion_equals_fixture(tiny, converted_target):
    out, names = load_checkpoint(converted_target)
    assert set(out) == set(tiny.hf), (sorted(set(out) ^ set(tiny.hf)))
    for k, ref in tiny.hf.items():
        assert out[k].dtype == np.float32, k
        assert out[k].shape == ref.shape, (k, out[k].shape, ref.shape)
        np.testing.assert_array_equal(out[k], ref, err_msg=k)
    # the hub layout
    for c, stored in names.items():
        assert stored.startswith(("vision_tower.vision_model.", "multi_modal_projector.linear.", "language_model.model.", "seeq.")), stored
    assert (converted_target / "model.safetensors").exists()
    assert not (converted_target / "model.safetensors.index.json").exists()


def test_config_matches_fixture(tiny, converted_target):
    cfg = json.loads((converted_target / "config.json").read_text())
    ref = tiny.cfg
    for k in ("hidden_size", "intermediate_size", "num_hidden_layers", "num_attention_heads", "num_key_value_heads",
              "head_dim", "rms_norm_eps", "hidden_act", "tie_word_embeddings", "bos_token_id", "eos_token_id", "pad_token_id",
              "model_type", "vocab_size", "rope_parameters", "num_image_tokens"):
        assert cfg["text_config"][k] == ref["text_config"][k], k
    for k in ("hidden_size", "intermediate_size", "num_hidden_layers", "num_attention_heads", "num_channels", "image_size",
              "patch_size", "layer_norm_eps", "hidden_act", "model_type", "projection_dim", "vision_use_head"):
        assert cfg["vision_config"][k] == ref["vision_config"][k], k
    for k in ("model_type", "projection_dim", "hidden_size", "tie_word_embeddings", "architectures"):
        assert cfg[k] == ref[k], k
    assert cfg["seeq"] == {**ref["seeq"], "max_task_tokens": 128, "subtask_conditioning": True}
    # transformers can read the same directory's config
    from transformers import PaliGemmaConfig

    hc = PaliGemmaConfig.from_pretrained(converted_target)
    assert hc.text_config.hidden_size == ref["text_config"]["hidden_size"]
    assert hc.text_config.head_dim == ref["text_config"]["head_dim"]
    assert hc.text_config.num_key_value_heads == ref["text_config"]["num_key_value_heads"]
    assert hc.vision_config.image_size == ref["vision_config"]["image_size"]
    assert hc.vision_config.num_attention_heads == ref["vision_config"]["num_attention_heads"]
    assert hc.projection_dim == ref["projection_dim"]


def test_tokenizer_and_norm_stats(tiny, converted_target):
    assert (converted_target / "tokenizer.json").read_bytes() == (FIXTURE / "tokenizer.json").read_bytes()
    ns = json.loads((converted_target / "norm_stats.json").read_text())
    assert ns == tiny.norm_stats  # openpi format (aloha_eef) and project format (galaxea_r1) both come out the same


def test_online_network_is_selected(tiny, converted_online, converted_target):
    on, _ = load_checkpoint(converted_online)
    tg, _ = load_checkpoint(converted_target)
    assert json.loads((converted_online / "config.json").read_text())["seeq"]["network"] == "online"
    f = flatten(tiny.online_net)
    np.testing.assert_array_equal(on["seeq.q_head.bias"], tiny.online_head["linear"]["bias"])
    np.testing.assert_array_equal(on["seeq.q_head.weight"], tiny.online_head["linear"]["kernel"].T)
    np.testing.assert_array_equal(on["seeq.value_token"], f["cls_token"].reshape(-1))
    np.testing.assert_array_equal(on["lm.norm.weight"], f["PaliGemma/llm/final_norm/scale"])
    np.testing.assert_array_equal(on["proj.linear.bias"], f["PaliGemma/img/head/bias"])
    differ = sorted(k for k in tg if not np.array_equal(tg[k], on[k]))
    assert differ == ["lm.norm.weight", "proj.linear.bias", "seeq.q_head.bias", "seeq.q_head.weight", "seeq.value_token"]


@pytest.fixture(scope="session")
def converted_sharded(tiny) -> Path:
    out = tiny.root / "out-sharded"
    run_converter(*convert_args(tiny, out, "--max-shard-gb", "0.0001"))  # 100 kB shards
    return out


@pytest.fixture(scope="session")
def converted_bf16(tiny) -> Path:
    out = tiny.root / "out-bf16"
    run_converter(*convert_args(tiny, out, "--dtype", "bfloat16"))
    return out


def test_sharded(converted_target, converted_sharded):
    ref, _ = load_checkpoint(converted_target)
    out = converted_sharded
    index = json.loads((out / "model.safetensors.index.json").read_text())
    files = sorted(set(index["weight_map"].values()))
    assert len(files) > 2 and files[0] == f"model-00001-of-{len(files):05d}.safetensors"
    assert sorted(p.name for p in out.glob("model*.safetensors")) == files
    assert not (out / "model.safetensors").exists()
    assert index["metadata"]["total_size"] == sum(v.nbytes for v in ref.values())
    for f in files:  # at most 100 kB of tensors per shard, unless one tensor alone is larger
        held = [k for k, v in index["weight_map"].items() if v == f]
        assert len(held) == 1 or sum(ref[canonical(k)].nbytes for k in held) <= 100_000, (f, held)
    got, _ = load_checkpoint(out)
    assert set(got) == set(ref)
    for k in ref:
        np.testing.assert_array_equal(got[k], ref[k], err_msg=k)


def test_bfloat16(converted_target, converted_bf16):
    ref, _ = load_checkpoint(converted_target)
    assert json.loads((converted_bf16 / "config.json").read_text())["dtype"] == "bfloat16"
    got16 = read_safetensors(converted_bf16 / "model.safetensors")
    assert {canonical(k) for k in got16} == set(ref)
    for k, v in got16.items():
        assert v.dtype.name == "bfloat16"
        r = ref[canonical(k)]
        np.testing.assert_array_equal(v, r.astype(v.dtype))  # round to nearest even (ml_dtypes)
        np.testing.assert_allclose(v.astype(np.float32), r, rtol=1e-2, atol=1e-6, err_msg=k)


def _map(fn, tree):
    return {k: _map(fn, v) if isinstance(v, dict) else fn(v) for k, v in tree.items()}


def qkv_unscanned_variant(net: dict, d: dict) -> dict:
    """The same network in the two other layouts openpi/big_vision can write: `qkv_einsum` (num_heads == num_kv_heads;
    the kv heads repeated per query group, which computes the same attention) and an unscanned SigLIP
    (`encoderblock_{i}`, no depth axis)."""
    net = _deepcopy(net)
    attn = net["PaliGemma"]["llm"]["layers"]["attn"]
    q, kv = attn.pop("q_einsum")["w"], attn.pop("kv_einsum")["w"]  # [L, N, D, H], [L, 2, K, D, H]
    group = d["N"] // d["K"]  # openpi: query head n uses kv head n // group ("B T (K G) H")
    k, v = np.repeat(kv[:, 0], group, axis=1), np.repeat(kv[:, 1], group, axis=1)
    attn["qkv_einsum"] = {"w": np.ascontiguousarray(np.stack([q, k, v], axis=1))}  # [L, 3, N, D, H]
    tr = net["PaliGemma"]["img"]["Transformer"]
    block = tr.pop("encoderblock")
    for i in range(d["Lv"]):
        tr[f"encoderblock_{i}"] = _map(lambda a, i=i: np.ascontiguousarray(a[i]), block)
    return net


@pytest.fixture(scope="session")
def converted_variant(tiny) -> Path:
    net = qkv_unscanned_variant(tiny.target_net, tiny.d)
    repo = tiny.root / "variant"
    save_orbax(repo / "params", {**tiny.critic, "target_q_network": net})
    out = tiny.root / "out-variant"
    args = convert_args(tiny, out)
    args[args.index("--orbax") + 1] = repo
    run_converter(*args)
    return out


def test_qkv_and_unscanned_layouts(tiny, converted_variant):
    d = tiny.d
    got, _ = load_checkpoint(converted_variant)
    assert set(got) == set(tiny.hf)
    group = d["N"] // d["K"]
    for k, ref in tiny.hf.items():
        if k.endswith(("self_attn.k_proj.weight", "self_attn.v_proj.weight")) and k.startswith("lm."):
            ref = np.repeat(ref.reshape(d["K"], d["H"], d["D"]), group, axis=0).reshape(d["N"] * d["H"], d["D"])
        np.testing.assert_array_equal(got[k], ref, err_msg=k)
    cfg = json.loads((converted_variant / "config.json").read_text())
    assert cfg["text_config"]["num_key_value_heads"] == d["N"]
    assert cfg["vision_config"]["num_hidden_layers"] == d["Lv"]


# ----------------------------------------------------------------------------------------------------------------
# 3. the converted checkpoint scores like the fixture in Rust
# ----------------------------------------------------------------------------------------------------------------
def write_png(path: Path, rgb: np.ndarray) -> None:
    h, w, _ = rgb.shape
    raw = b"".join(b"\x00" + rgb[y].tobytes() for y in range(h))

    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)

    path.write_bytes(b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0))
                     + chunk(b"IDAT", zlib.compress(raw)) + chunk(b"IEND", b""))


@pytest.fixture(scope="session")
def requests(tiny) -> list[Path]:
    d = tiny.root / "requests"
    d.mkdir()
    rng = np.random.default_rng(7)
    size = tiny.cfg["vision_config"]["image_size"]
    for cam in CAMERAS:
        write_png(d / f"{cam}.png", rng.integers(0, 256, (size, size, 3), dtype=np.uint8))
    stats = tiny.norm_stats["aloha_eef"]["actions"]
    q01, q99 = np.array(stats["q01"]), np.array(stats["q99"])
    cand = q01 + rng.uniform(-0.2, 1.2, (3, HORIZON, 14)) * (q99 - q01)
    reqs = []
    for name, body in {
        "given_subtask.json": {"task": "pick up the red cup and place it in the bin", "embodiment": "aloha_eef",
                               "images": {c: f"{c}.png" for c in CAMERAS}, "subtask": "pick up the red cup",
                               "candidates": cand.tolist(), "valid_steps": 6, "normalized": False},
        "decode_missing_cam.json": {"task": "close the gripper", "embodiment": "aloha_eef",
                                    "images": {c: f"{c}.png" for c in CAMERAS if c != "left_wrist_0_rgb"},
                                    "candidates": cand[:2].tolist(), "normalized": False},
    }.items():
        (d / name).write_text(json.dumps(body))
        reqs.append(d / name)
    return reqs


def seeq_score(ckpt: Path, request: Path) -> dict:
    if not SEEQ_BIN.exists():
        pytest.fail(f"the seeq binary is missing at {SEEQ_BIN}: run `cargo build` first (or set SEEQ_BIN)")
    r = subprocess.run([str(SEEQ_BIN), "score", "--checkpoint", str(ckpt), "--request", str(request)],
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, f"seeq score failed on {ckpt}:\n{r.stderr}"
    try:
        return json.loads(r.stdout)
    except ValueError:
        lines = [line for line in r.stdout.splitlines() if line.strip().startswith("{")]
        assert lines, f"no JSON on stdout:\n{r.stdout}"
        return json.loads(lines[-1])


def test_rust_scores_converted_like_fixture(tiny, converted_target, converted_online, converted_sharded, converted_bf16,
                                           converted_variant, requests):
    for req in requests:
        ref = seeq_score(FIXTURE, req)
        # the qkv variant is multi-head attention with repeated kv heads: the same function, computed differently
        for ckpt in (converted_target, converted_sharded, converted_variant):
            got = seeq_score(ckpt, req)
            assert len(got["q_values"]) == len(ref["q_values"]) > 0
            np.testing.assert_allclose(got["q_values"], ref["q_values"], rtol=0, atol=1e-5, err_msg=f"{ckpt.name} {req.name}")
            assert got["subtask"] == ref["subtask"] and got["best_index"] == ref["best_index"]
        # bfloat16 weights: the same network up to rounding
        np.testing.assert_allclose(seeq_score(converted_bf16, req)["q_values"], ref["q_values"], rtol=0, atol=0.05)
        online = seeq_score(converted_online, req)
        assert np.max(np.abs(np.array(online["q_values"]) - np.array(ref["q_values"]))) > 1e-3, \
            "the online network must score differently from the target network"


# ----------------------------------------------------------------------------------------------------------------
# 4. SentencePiece -> tokenizer.json
# ----------------------------------------------------------------------------------------------------------------
SP_CORPUS = [
    "pick up the red cup and place it in the bin", "hang the shirt on the rack", "seal the lid of the container",
    "pack the groceries into the bag", "grasp the left corner of the towel", "fold the towel in half",
    "push the box 12 cm to the left", "Open the drawer.", "close the gripper!", "move the right arm up slowly",
]


def train_sentencepiece(path: Path) -> None:
    import sentencepiece as spm

    buf = io.BytesIO()
    spm.SentencePieceTrainer.train(
        sentence_iterator=iter(SP_CORPUS * 20), model_writer=buf, model_type="bpe", vocab_size=400,
        byte_fallback=True, character_coverage=1.0, hard_vocab_limit=False,
        pad_id=0, eos_id=1, bos_id=2, unk_id=3, pad_piece="<pad>", eos_piece="<eos>", bos_piece="<bos>", unk_piece="<unk>",
        user_defined_symbols=["\n"],
        # Gemma's normalizer settings: no dummy prefix, whitespace kept as is, no NFKC
        add_dummy_prefix=False, remove_extra_whitespaces=False, normalization_rule_name="identity",
        split_digits=True, allow_whitespace_only_pieces=True, minloglevel=2,
    )
    path.write_bytes(buf.getvalue())


def test_sentencepiece_model_is_converted(tiny):
    import sentencepiece as spm
    from tokenizers import Tokenizer

    model = tiny.root / "tiny_spm.model"
    train_sentencepiece(model)
    sp = spm.SentencePieceProcessor(model_file=str(model))
    assert sp.piece_to_id("\n") == 4
    out = tiny.root / "out-spm"
    args = convert_args(tiny, out)
    args[args.index("--tokenizer") + 1] = model
    run_converter(*args)
    tok = Tokenizer.from_file(str(out / "tokenizer.json"))
    assert tok.token_to_id("<bos>") == 2 and tok.token_to_id("<eos>") == 1 and tok.token_to_id("<pad>") == 0
    assert max(tok.get_vocab(with_added_tokens=True).values()) < sp.get_piece_size()
    for s in ["fold the towel ", "grasp the left corner", "\n", "hang  the shirt\n", "push 1234 cm", "Zebra ünïcode ✓ 你好",
              " leading space", "Open the drawer.\nclose it", "tab\there", "a\n\nb", "unseen wordz xyzzy"]:
        assert tok.encode(s, add_special_tokens=False).ids == sp.encode(s), repr(s)
    assert tok.encode("\n", add_special_tokens=False).ids == [4]
    assert tok.decode(sp.encode("fold the towel\n")) == "fold the towel\n"


# ----------------------------------------------------------------------------------------------------------------
# 5. clear failures
# ----------------------------------------------------------------------------------------------------------------
def _write_variant(tiny, name: str, critic: dict) -> Path:
    repo = tiny.root / name
    save_orbax(repo / "params", critic)
    return repo


def test_missing_leaf_fails_with_listing(tiny):
    net = _deepcopy(tiny.target_net)
    del net["PaliGemma"]["llm"]["layers"]["attn"]["kv_einsum"]
    repo = _write_variant(tiny, "missing-leaf", {**tiny.critic, "target_q_network": net})
    args = convert_args(tiny, tiny.root / "out-missing")
    args[args.index("--orbax") + 1] = repo
    r = run_converter(*args, check=False)
    assert r.returncode == 1, r.stderr
    assert "required leaves are missing" in r.stderr and "target_q_network/PaliGemma/llm/layers/attn/kv_einsum/w" in r.stderr
    d = tiny.d
    assert f"llm/layers/attn/q_einsum/w {[d['L'], d['N'], d['D'], d['H']]} float32" in r.stderr  # what was found
    assert not (tiny.root / "out-missing" / "model.safetensors").exists()


def test_missing_network_fails(tiny):
    repo = _write_variant(tiny, "online-only", {"q_network": tiny.online_net, "q_head": tiny.online_head})
    args = convert_args(tiny, tiny.root / "out-nonet")
    args[args.index("--orbax") + 1] = repo
    r = run_converter(*args, check=False)
    assert r.returncode == 1 and "target_q_network" in r.stderr and "q_network" in r.stderr, r.stderr


def test_bad_network_value_fails(tiny):
    r = run_converter(*convert_args(tiny, tiny.root / "out-bad", "--network", "best"), check=False)
    assert r.returncode == 2 and "--network" in r.stderr and "invalid choice" in r.stderr, r.stderr


def test_unsupported_leaf_fails(tiny):
    net = _deepcopy(tiny.target_net)
    net["cls_layer_norm"] = {"scale": np.ones(tiny.d["D"], np.float32), "bias": np.zeros(tiny.d["D"], np.float32)}
    repo = _write_variant(tiny, "cls-ln", {**tiny.critic, "target_q_network": net})
    args = convert_args(tiny, tiny.root / "out-clsln")
    args[args.index("--orbax") + 1] = repo
    r = run_converter(*args, check=False)
    assert r.returncode == 1 and "cls_layer_norm" in r.stderr, r.stderr


def test_bad_norm_stats_fail(tiny):
    short = tiny.root / "short_norm.json"
    short.write_text(json.dumps({"norm_stats": {"actions": {"q01": [0.0] * 13, "q99": [1.0] * 13}}}))
    per_step = tiny.root / "per_step_norm.json"
    per_step.write_text(json.dumps({"norm_stats": {"action_diff": {"q01": [[0.0] * 14] * 3, "q99": [[1.0] * 14] * 3}}}))
    for path, extra, needle in ((short, [], "action_dim is 14"), (per_step, ["--norm-key", "action_diff"], "have 3 steps, the action horizon is")):
        args = ["--orbax", tiny.repo, "--tokenizer", FIXTURE / "tokenizer.json", "--norm-stats", f"aloha_eef={path}",
                "--out", tiny.root / f"out-{path.stem}", *extra]
        r = run_converter(*args, check=False)
        assert r.returncode == 1 and needle in r.stderr, r.stderr


def test_per_step_norm_stats_are_carried_over_cut_to_the_horizon(tiny):
    rows = int(HORIZON) + 2
    per_step = tiny.root / "per_step_ok.json"
    q01 = [[-0.1 * (s + 1)] * 14 for s in range(rows)]
    q99 = [[0.1 * (s + 1)] * 14 for s in range(rows)]
    per_step.write_text(json.dumps({"norm_stats": {"action_diff": {"q01": q01, "q99": q99}}}))
    out = tiny.root / "out-per-step"
    args = ["--orbax", tiny.repo, "--tokenizer", FIXTURE / "tokenizer.json", "--norm-stats", f"aloha_eef={per_step}",
            "--norm-key", "action_diff", "--action-horizon", HORIZON, "--out", out]
    run_converter(*args)
    stats = json.loads((out / "norm_stats.json").read_text())["aloha_eef"]["actions"]
    assert len(stats["q01"]) == int(HORIZON) and len(stats["q01"][0]) == 14
    assert stats["q99"][-1][0] == pytest.approx(0.1 * int(HORIZON))
