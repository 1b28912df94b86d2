#!/usr/bin/env bash
# One check of a CUDA machine for the paper recipe, printed as one table:
#   - the paper preset's training step (published sizes, random init: bench/paper_train.py),
#     its training throughput (samples/s at BATCH) and peak GPU memory;
#   - decision latency of the paper policy, T=4 history from the feature cache, bf16 (target <= 25 ms
#     per chunk on an H100: bench/policy_latency.py);
#   - LIBERO rendering through EGL (the GL renderer must be NVIDIA's, not Mesa) and ms per env step.
# Without CUDA it says so, skips the paper parts and runs the same scripts on the tiny preset
# (a smoke test of this script), and the rendering check on whatever EGL there is.
#
# Usage: bash bench/gpu_check.sh            (STEPS=5 BATCH=20 by default)
#        STEPS=3 BATCH=8 bash bench/gpu_check.sh
set -euo pipefail
cd "$(dirname "$0")/.."
export MUJOCO_GL="${MUJOCO_GL:-egl}" PYOPENGL_PLATFORM="${PYOPENGL_PLATFORM:-egl}"
export PYTHONPATH="${PYTHONPATH:+$PYTHONPATH:}$PWD"
OUT="$(mktemp -d)"
trap 'rm -rf "$OUT"' EXIT

if python -c "import torch, sys; sys.exit(0 if torch.cuda.is_available() else 1)"; then
    PRESET=paper DEVICE=cuda STEPS="${STEPS:-5}" BATCH="${BATCH:-20}" AMP=--amp
else
    echo "[gpu_check] no CUDA device: the paper training step, throughput and latency are skipped;" \
        "running the same scripts on the tiny preset on the CPU instead (a smoke test of this check)"
    PRESET=tiny DEVICE=cpu STEPS=2 BATCH=2 AMP=
fi

python bench/paper_train.py --preset "$PRESET" --device "$DEVICE" --steps "$STEPS" --batch "$BATCH" $AMP \
    --json "$OUT/train.json" > "$OUT/train.log" 2>&1 || { tail -20 "$OUT/train.log"; echo "[gpu_check] training step failed"; }
python bench/policy_latency.py --presets "$PRESET" --device "$DEVICE" --history 4 --dtypes bf16 fp32 \
    --repeats 20 --json "$OUT/latency.json" > "$OUT/latency.log" 2>&1 || { tail -20 "$OUT/latency.log"; echo "[gpu_check] latency failed"; }
python - "$OUT/render.json" > "$OUT/render.log" 2>&1 <<'EOF' || { tail -20 "$OUT/render.log"; echo "[gpu_check] rendering failed"; }
import json, sys, time
import torch
from OpenGL import GL
from stemvla.envs.libero import make_libero_env
env = make_libero_env("libero_spatial", 0, image_size=128, settle_steps=1, hard_reset=False)
td = env.reset()
sim = env.base_env._env.env.sim
sim._render_context_offscreen.gl_ctx.make_current()
renderer = GL.glGetString(GL.GL_RENDERER).decode()
start, steps = time.perf_counter(), 30
for _ in range(steps):  # both cameras at 128 px rendered every step
    td = env.step(td.set("action", torch.zeros(7)))["next"]
json.dump({"renderer": renderer, "ms_per_step": (time.perf_counter() - start) / steps * 1e3}, open(sys.argv[1], "w"))
env.close()
EOF

python - "$OUT" "$PRESET" <<'EOF'
import json, os, sys
import torch
out, preset = sys.argv[1], sys.argv[2]
def load(name):
    path = os.path.join(out, name)
    return json.load(open(path)) if os.path.exists(path) else None
rows = [("device", torch.cuda.get_device_name(0) if torch.cuda.is_available() else "cpu (no CUDA)", "", "")]
train = load("train.json")
if train:
    rows += [
        (f"{preset} training step ({train['dtype']}, batch {train['batch']})", f"{train['s_per_step']} s/step, "
         f"loss {train['loss_first']} -> {train['loss_last']}", "finite loss", "ok"),
        ("training throughput", f"{train['samples_per_s']} samples/s", "", ""),
        ("parameters (trainable / frozen)", f"{train['params_trainable_M']}M / {train['params_frozen_M']}M", "", ""),
        ("peak memory", f"{train['peak_cuda_GiB']} GiB GPU" if train["peak_cuda_GiB"] is not None
         else f"{train['peak_rss_GiB']} GiB RSS", "", ""),
    ]
else:
    rows.append((f"{preset} training step", "failed (see above)", "", "FAILED"))
latency = load("latency.json")
for r in (latency or {}).get("rows", []):
    target = preset == "paper" and r["dtype"] == "bf16"
    rows.append((f"decision latency ({r['preset']}, {r['dtype']}, T={r['history']}, cached)",
                 f"{r['cached_ms']:.1f} ms/chunk", "<= 25 ms (H100)" if target else "",
                 ("ok" if r["cached_ms"] <= 25 else "MISSED") if target else ""))
if latency is None:
    rows.append(("decision latency", "failed (see above)", "", "FAILED"))
render = load("render.json")
if render:
    nvidia = "NVIDIA" in render["renderer"]
    rows.append(("EGL renderer", render["renderer"], "NVIDIA", "ok" if nvidia else "not NVIDIA"))
    rows.append(("LIBERO env step (2 cameras, 128 px)", f"{render['ms_per_step']:.1f} ms", "", ""))
else:
    rows.append(("EGL rendering", "failed (see above)", "", "FAILED"))
print("\n| check | value | target | status |\n|---|---|---|---|")
for row in rows:
    print("| " + " | ".join(str(c) for c in row) + " |")
EOF
