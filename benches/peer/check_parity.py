#!/usr/bin/env python3
"""Proves the peer exact on the committed parity fixture (tests/fixtures/parity) before it is timed.

For each fixture case it builds REQ.npz from the fixture's raw inputs exactly as a client would (images ->
x/255*2-1 CHW, tokenization with the checkpoint's tokenizer.json, quantile normalization with norm_stats.json,
(x - q01)/(q99 - q01 + 1e-6)*2 - 1 clipped to +-norm_clip), runs peer.py's CLI on it and compares:
  - Q-values with `<case>.q_values` (max relative error <= 1e-4),
  - decoded ids with `<case>.decoded_ids` (exactly), for the decode cases.
It does so for both attention implementations, and once more on a copy of the checkpoint with its tensors
renamed to the hub layout (the layout the project writes), which must give the same Q-values.

    /work/venvs/peer/bin/python benches/peer/check_parity.py [--fixture tests/fixtures/parity] [--runs 5]

Exits non-zero on any mismatch.
"""

import argparse
import json
import os
import shutil
import sys
import tempfile

import numpy as np
from safetensors.numpy import load_file

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
import peer  # noqa: E402

REPO = os.path.dirname(os.path.dirname(HERE))
Q_REL_TOL = 1e-4


def normalize(actions, stats, clip):
    q01 = np.asarray(stats["q01"], np.float32)
    q99 = np.asarray(stats["q99"], np.float32)
    if q01.ndim == 2:  # per-step tables: one row per step
        q01, q99 = q01[: actions.shape[1]], q99[: actions.shape[1]]
    x = (actions.astype(np.float32) - q01) / (q99 - q01 + np.float32(1e-6)) * np.float32(2) - np.float32(1)
    return np.clip(x, -clip, clip).astype(np.float32)


def clean(text):
    """The server's prompt cleaning (src/preprocess/prompt.rs, openpi's): trimmed, `_` and newlines as spaces."""
    return text.strip().replace("_", " ").replace("\n", " ")


def request_from_raw(ckpt, images, task, subtask, candidates, valid_steps, embodiment, normalized=False):
    """REQ.npz content from what a client sends, preprocessed the way the server does it.

    images: {camera: HxWx3 uint8} at the model's image size (the server's bilinear resize is the identity
    then; a camera left out is missing); task / subtask: text (subtask None: decode it); candidates:
    N x H x action_dim raw actions, quantile-normalized here with the checkpoint's norm_stats.json unless
    `normalized`. Tokenization with the checkpoint's tokenizer.json: [BOS] + enc(task + " ") + enc(subtask)."""
    from tokenizers import Tokenizer

    with open(os.path.join(ckpt, "config.json")) as f:
        config = json.load(f)
    seeq, size = config["seeq"], config["vision_config"]["image_size"]
    with open(os.path.join(ckpt, "norm_stats.json")) as f:
        norm_stats = json.load(f)
    tok = Tokenizer.from_file(os.path.join(ckpt, "tokenizer.json"))
    enc = lambda s: tok.encode(s, add_special_tokens=False).ids
    bos = tok.token_to_id("<bos>")
    newline = enc("\n")
    assert len(newline) == 1, newline

    cams = [c for c in seeq["camera_names"] if c in images]
    for c in cams:
        if images[c].shape != (size, size, 3) or images[c].dtype != np.uint8:
            raise ValueError(f"images[{c}]: {images[c].shape} {images[c].dtype}, want {size}x{size}x3 uint8 "
                             "(no resize here)")
    pixels = np.stack([images[c].astype(np.float32).transpose(2, 0, 1) / 255 * 2 - 1
                       for c in cams]).astype(np.float32)
    task_ids = [bos] + enc(clean(task) + " ")
    decode = subtask is None
    text_ids = task_ids if decode else task_ids + (enc(clean(subtask)) if clean(subtask) else [])
    actions = candidates if normalized else normalize(candidates, norm_stats[embodiment]["actions"],
                                                        seeq["norm_clip"])
    return {
        "pixels": pixels,
        "text_ids": np.asarray(text_ids, np.int64),
        "task_len": np.asarray(len(task_ids)),
        "newline_id": np.asarray(newline[0]),
        "actions": np.asarray(actions, np.float32),
        "valid_steps": np.asarray(valid_steps),
        "decode": np.asarray(int(decode)),
    }


def build_request(name, case, expected, ckpt):
    """REQ.npz content for one fixture case, from its raw inputs."""
    images = {c: expected[f"{name}.image.{c}"] for c in case["cameras"]}
    req = request_from_raw(ckpt, images, case["task"], case["subtask"], expected[f"{name}.candidates"],
                           case["valid_steps"], case["embodiment"], case["normalized"])
    # The fixture's full text (task + subtask + "\n") must be what this tokenization gives.
    full = expected[f"{name}.text_ids"].tolist()
    sub = expected[f"{name}.decoded_ids"].tolist() if case["subtask"] is None else []
    text_ids = req["text_ids"].tolist()
    assert full == text_ids + sub + [int(req["newline_id"])], (name, full, text_ids)
    return req


def hub_layout_copy(ckpt, out_dir):
    """The fixture's checkpoint with transformers-5 internal names rewritten to the hub's."""
    from safetensors.numpy import save_file

    renames = [("model.language_model.", "language_model.model."),
               ("model.vision_tower.", "vision_tower.vision_model."),
               ("model.multi_modal_projector.", "multi_modal_projector.")]
    tensors = {}
    for k, v in load_file(os.path.join(ckpt, "model.safetensors")).items():
        for old, new in renames:
            if k.startswith(old):
                k = new + k[len(old):]
        tensors[k] = v
    assert not any(k.startswith("model.") for k in tensors)
    os.makedirs(out_dir)
    for fn in ("config.json", "tokenizer.json", "norm_stats.json"):
        shutil.copy(os.path.join(ckpt, fn), out_dir)
    save_file(tensors, os.path.join(out_dir, "model.safetensors"), metadata={"format": "pt"})
    return out_dir


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--fixture", default=os.path.join(REPO, "tests", "fixtures", "parity"))
    p.add_argument("--runs", type=int, default=5)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--keep", help="write the REQ.npz / RESULT.json files here instead of a temporary folder")
    args = p.parse_args()

    ckpt = os.path.join(args.fixture, "checkpoint")
    with open(os.path.join(args.fixture, "cases.json")) as f:
        cases = json.load(f)
    expected = load_file(os.path.join(args.fixture, "expected.safetensors"))
    work = args.keep or tempfile.mkdtemp(prefix="seeq-peer-parity-")
    os.makedirs(work, exist_ok=True)
    hub = hub_layout_copy(ckpt, os.path.join(tempfile.mkdtemp(prefix="seeq-peer-hub-"), "checkpoint"))

    failures, rows = [], []
    for name, case in cases.items():
        req = build_request(name, case, expected, ckpt)
        req_path = os.path.join(work, f"{name}.npz")
        np.savez(req_path, **req)
        for label, ckpt_dir, attn in [("sdpa", ckpt, "sdpa"), ("eager", ckpt, "eager"), ("sdpa/hub", hub, "sdpa")]:
            out = os.path.join(work, f"{name}.{label.replace('/', '-')}.json")
            r = peer.main(["--checkpoint", ckpt_dir, "--request", req_path, "--runs", str(args.runs),
                           "--threads", str(args.threads), "--attn", attn, "--out", out])
            q = np.asarray(r["q_values"], np.float32)
            want = expected[f"{name}.q_values"]
            abs_err = float(np.max(np.abs(q - want)))
            rel_err = float(np.max(np.abs(q - want) / np.abs(want)))
            ok = q.shape == want.shape and rel_err <= Q_REL_TOL
            ids_ok = True
            if case["subtask"] is None:
                ids_ok = r["decoded_ids"] == expected[f"{name}.decoded_ids"].tolist()
                if r["decoded_text"] != case["decoded_subtask_text"]:
                    ids_ok = False
            elif r["decoded_ids"] is not None:
                ids_ok = False
            if not (ok and ids_ok):
                failures.append((name, label, q.tolist(), want.tolist(), r["decoded_ids"]))
            m = r["median_ms"]
            rows.append(f"{name:24s} {label:9s} N={len(q)} q max abs {abs_err:.2e} rel {rel_err:.2e}"
                        f"{' ids ok' if case['subtask'] is None and ids_ok else ''}"
                        f"  median ms: prefix {m['prefix']:.2f} decode {m['decode']:.2f} suffix {m['suffix']:.2f}"
                        f" total {m['total']:.2f}  {'OK' if ok and ids_ok else 'FAIL'}")
            print(rows[-1], flush=True)

    shutil.rmtree(os.path.dirname(hub))
    if args.keep:
        print(f"requests and results in {work}")
    else:
        shutil.rmtree(work)
    if failures:
        for f in failures:
            print("MISMATCH", f)
        sys.exit(1)
    print(f"parity: all {len(rows)} runs within {Q_REL_TOL} relative, decoded ids exact")


if __name__ == "__main__":
    main()
