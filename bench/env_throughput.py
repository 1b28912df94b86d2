"""LIBERO env throughput and rendering cost on this machine (prints tables; not a test).

Sections (``--sections``, default all):

- ``render``: why a LIBERO camera frame is slow under Mesa, per camera and render setting (the last
  one ``render_mode="lowpoly"``'s decimated meshes): CPU and wall ms per frame, and the pixel change
  against the default images.
- ``step``: raw torchrl ``LiberoEnv`` vs :func:`stemvla.envs.make_libero_env` with history and the
  feature cache, steps/s and ratio (target >= 0.95); encoder cost reported separately.
- ``parallel``: one in-process env vs a 2-worker ``ParallelEnv`` (env steps/s), and the fast and
  lowpoly render modes.
- ``reset``: hard vs soft reset and the settle steps.

CPU ms come from ``time.process_time`` (all threads of this process, llvmpipe's included): they do not
grow when other jobs share the cores, wall ms do. Segments of the compared envs are interleaved
(A B C A B C ...) so load drift hits them alike.

Example:
    python bench/env_throughput.py --size 128 --steps 30
    python bench/env_throughput.py --sections render
"""

from __future__ import annotations

import argparse
import os
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch

from stemvla.envs.libero import (
    AGENTVIEW_CAMERA,
    SUITE_MAX_STEPS,
    WRIST_CAMERA,
    make_libero_env,
    task_init_states,
)
from stemvla.envs.lowpoly import decimate_visual_meshes


def _load() -> str:
    return "load avg " + " ".join(f"{x:.1f}" for x in os.getloadavg()) + f" on {os.cpu_count()} cores"


def _table(title: str, header: list[str], rows: list[list[str]]) -> None:
    widths = [max(len(str(x)) for x in col) for col in zip(header, *rows)]
    print(f"\n## {title}\n")
    print("| " + " | ".join(h.ljust(w) for h, w in zip(header, widths)) + " |")
    print("|" + "|".join("-" * (w + 2) for w in widths) + "|")
    for row in rows:
        print("| " + " | ".join(str(x).ljust(w) for x, w in zip(row, widths)) + " |")


# --- render ------------------------------------------------------------------------------------


def _sim(env):
    return env.base_env._env.env.sim


def _set_render(
    sim, *, msaa: int, reflections: bool, buffer: tuple[int, int] = (640, 480), rebuild: bool = False
) -> None:
    import mujoco

    ctx = sim._render_context_offscreen
    ctx.scn.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = int(reflections)
    model = sim.model._model
    vis = model.vis
    if rebuild or (vis.quality.offsamples, vis.global_.offwidth, vis.global_.offheight) != (msaa, *buffer):
        vis.quality.offsamples = msaa
        vis.global_.offwidth, vis.global_.offheight = buffer
        ctx.gl_ctx.make_current()
        ctx.con.free()
        ctx.con = mujoco.MjrContext(model, mujoco.mjtFontScale.mjFONTSCALE_150)
        mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN, ctx.con)


def _frame_cost(sim, camera: str, size: int, n: int) -> tuple[float, float, np.ndarray]:
    ctx = sim._render_context_offscreen
    cam = sim.model.camera_name2id(camera)
    ctx.render(size, size, cam)
    img = ctx.read_pixels(size, size)
    w0, c0 = time.perf_counter(), time.process_time()
    for _ in range(n):
        ctx.render(size, size, cam)
        ctx.read_pixels(size, size)
    return (time.perf_counter() - w0) / n * 1e3, (time.process_time() - c0) / n * 1e3, img


def _scene_stats(sim) -> list[list[str]]:
    import mujoco
    from OpenGL import GL

    m = sim.model._model
    ctx = sim._render_context_offscreen
    ctx.gl_ctx.make_current()
    shown = [g for g in range(m.ngeom) if ctx.vopt.geomgroup[m.geom_group[g]]]
    faces = sum(
        int(m.mesh_facenum[m.geom_dataid[g]]) for g in shown if m.geom_type[g] == mujoco.mjtGeom.mjGEOM_MESH
    )
    mirrors = [
        mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, g)
        for g in shown
        if m.geom_matid[g] >= 0
        and m.mat_reflectance[m.geom_matid[g]] > 0
        and m.geom_type[g] in (mujoco.mjtGeom.mjGEOM_PLANE, mujoco.mjtGeom.mjGEOM_BOX)
    ]
    return [
        ["GL renderer", GL.glGetString(GL.GL_RENDERER).decode()],
        [
            "LP_NUM_THREADS / GALLIUM_DRIVER",
            f"{os.environ.get('LP_NUM_THREADS', 'unset')} / {os.environ.get('GALLIUM_DRIVER', 'unset')}",
        ],
        ["offscreen buffer (offwidth x offheight)", f"{m.vis.global_.offwidth} x {m.vis.global_.offheight}"],
        ["MSAA samples (vis.quality.offsamples)", str(m.vis.quality.offsamples)],
        [
            "shadow map (vis.quality.shadowsize) / shadow-casting lights",
            f"{m.vis.quality.shadowsize} / {int(m.light_castshadow.sum())} of {m.nlight}",
        ],
        ["mesh triangles drawn per pass (visible groups)", f"{faces:,} in {len(shown)} geoms"],
        ["reflective planes/boxes (each adds a full scene pass)", ", ".join(mirrors) or "none"],
    ]


def bench_render(args) -> None:
    env = make_libero_env(args.suite, args.task, image_size=args.size, settle_steps=0, hard_reset=False)
    env.reset()
    sim = _sim(env)
    _table(f"Scene ({args.suite} task {args.task}, {_load()})", ["what", "value"], _scene_stats(sim))
    small = (args.size, args.size)
    configs = [
        ("default (MSAA 4, reflections)", 4, True, (640, 480)),
        ("default, offscreen buffer = image size", 4, True, small),
        ("no reflections", 4, False, (640, 480)),
        ("no MSAA", 0, True, (640, 480)),
        ("fast: no MSAA, no reflections", 0, False, (640, 480)),
    ]
    rows, by_size, ref = [], [], {}

    def measure(name: str) -> None:
        for cam in (AGENTVIEW_CAMERA, WRIST_CAMERA):
            wall, cpu, img = _frame_cost(sim, cam, args.size, args.frames)
            ref.setdefault(cam, img.astype(np.int16))
            diff = np.abs(img.astype(np.int16) - ref[cam])
            rows.append(
                [
                    name,
                    cam,
                    f"{cpu:.1f}",
                    f"{wall:.1f}",
                    f"{diff.mean():.2f}",
                    f"{100 * (diff.max(-1) > 10).mean():.1f}%",
                ]
            )

    def measure_sizes(name: str) -> None:
        for size in (32, args.size, 256):
            _, cpu, _ = _frame_cost(sim, AGENTVIEW_CAMERA, size, args.frames)
            by_size.append([name, f"{size}x{size}", f"{cpu:.1f}"])

    for name, msaa, refl, buffer in configs:
        _set_render(sim, msaa=msaa, reflections=refl, buffer=buffer)
        measure(name)
    for name, msaa, refl, buffer in (configs[0], configs[-1]):
        _set_render(sim, msaa=msaa, reflections=refl, buffer=buffer)
        measure_sizes(name)
    # last, as it rewrites the model in place: what render_mode="lowpoly" does
    report = decimate_visual_meshes(sim.model._model)
    _set_render(sim, msaa=0, reflections=False, rebuild=True)  # the context uploads the meshes when made
    measure(f"lowpoly: fast + visual meshes {report.faces_before:,} -> {report.faces_after:,} triangles")
    measure_sizes("lowpoly")
    _table(
        f"Render cost per camera frame, {args.size}x{args.size} ({_load()})",
        ["setting", "camera", "CPU ms", "wall ms", "mean |diff| /255", "px changed >10"],
        rows,
    )
    _table(
        "Cost vs resolution (agentview): a fixed per-frame cost, not pixels",
        ["setting", "size", "CPU ms"],
        by_size,
    )
    env.close()


# --- step throughput -----------------------------------------------------------------------------


class ConvEncoder(torch.nn.Module):
    """A small frozen per-frame encoder: uint8 ``[...,3,S,S]`` -> ``[..., (S/16)^2, 64]``."""

    def __init__(self) -> None:
        super().__init__()
        self.conv = torch.nn.Conv2d(3, 64, kernel_size=16, stride=16)

    def forward(self, frames: torch.Tensor) -> torch.Tensor:
        lead = frames.shape[:-3]
        x = self.conv(frames.reshape(-1, *frames.shape[-3:]).float() / 255.0)
        return x.flatten(-2).transpose(-1, -2).reshape(*lead, -1, 64)


def _vggt_tiny() -> Callable[[torch.Tensor], torch.Tensor]:
    from stemvla.modules.vggt import VGGTAggregator, VGGTAggregatorConfig, VGGTFeaturesNet

    return VGGTFeaturesNet(VGGTAggregator(VGGTAggregatorConfig.tiny()), image_size=56, pool=2).eval()


def _encoder_ms(encoder, size: int, n: int = 20) -> float:
    frame = torch.randint(0, 255, (3, size, size), dtype=torch.uint8)
    with torch.no_grad():
        encoder(frame)
        c0 = time.process_time()
        for _ in range(n):
            encoder(frame)
    return (time.process_time() - c0) / n * 1e3


@dataclass
class Meter:
    wall: float = 0.0
    cpu: float = 0.0
    steps: int = 0


def _activate(env) -> None:
    """Make this env's EGL context current (raw torchrl LiberoEnv does not; see envs.libero)."""
    base = env.base_env if hasattr(env, "base_env") else env
    base._env.env.sim._render_context_offscreen.gl_ctx.make_current()


def _segment(env, td, actions: torch.Tensor, meter: Meter):
    _activate(env)
    w0, c0 = time.perf_counter(), time.process_time()
    for a in actions:
        td["action"] = a.expand(env.action_spec.shape)
        td = env.step_and_maybe_reset(td)[1]
    meter.wall += time.perf_counter() - w0
    meter.cpu += time.process_time() - c0
    meter.steps += len(actions)
    return td


def _actions(n: int, seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    a = (torch.rand(n, 7, generator=g) * 2 - 1) * 0.3
    a[:, -1] = torch.where(torch.rand(n, generator=g) > 0.5, 1.0, -1.0)
    return a


def bench_step(args) -> None:
    from torchrl.envs import LiberoEnv

    states = task_init_states(args.suite, args.task)
    common = dict(image_size=args.size, settle_steps=args.settle)
    envs: dict[str, object] = {
        "raw torchrl LiberoEnv (2 cameras)": LiberoEnv(
            args.suite,
            args.task,
            camera_height=args.size,
            camera_width=args.size,
            wrist_camera=WRIST_CAMERA,
            init_states=states,
            init_state_mode="cycle",
            max_episode_steps=SUITE_MAX_STEPS.get(args.suite, 512),
            settle_steps=args.settle,
        ),
        f"ours: state8 + gripper + history T={args.history}": make_libero_env(
            args.suite, args.task, history=args.history, **common
        ),
        f"ours + feature cache (conv, T={args.history})": make_libero_env(
            args.suite, args.task, history=args.history, feature_encoder=ConvEncoder().eval(), **common
        ),
    }
    enc_ms = {f"ours + feature cache (conv, T={args.history})": _encoder_ms(ConvEncoder().eval(), args.size)}
    if args.vggt:
        name = f"ours + feature cache (VGGT tiny, T={args.history})"
        envs[name] = make_libero_env(
            args.suite, args.task, history=args.history, feature_encoder=_vggt_tiny(), **common
        )
        enc_ms[name] = _encoder_ms(_vggt_tiny(), args.size)
    tds = {}
    for name, env in envs.items():
        _activate(env)
        tds[name] = env.reset()
    meters = {name: Meter() for name in envs}
    acts = _actions(args.steps)
    for _ in range(args.rounds):
        for name, env in envs.items():
            tds[name] = _segment(env, tds[name], acts, meters[name])
    raw = meters[next(iter(envs))]
    rows = []
    for name, m in meters.items():
        cpu_ms, wall_ms = m.cpu / m.steps * 1e3, m.wall / m.steps * 1e3
        enc = enc_ms.get(name)
        excl = raw.cpu / m.steps * 1e3 / (cpu_ms - enc) if enc is not None else None
        rows.append(
            [
                name,
                f"{1e3 / wall_ms:.2f}",
                f"{wall_ms:.0f}",
                f"{cpu_ms:.0f}",
                f"{raw.cpu / m.cpu:.3f}",
                "-" if enc is None else f"{enc:.2f}",
                "-" if excl is None else f"{excl:.3f}",
            ]
        )
    _table(
        f"Env step throughput, {args.size}x{args.size}, {args.rounds}x{args.steps} steps each, interleaved ({_load()})",
        [
            "env",
            "steps/s (wall)",
            "wall ms/step",
            "CPU ms/step",
            "ratio vs raw (CPU)",
            "encoder CPU ms/call",
            "ratio excl. encoder",
        ],
        rows,
    )
    for env in envs.values():
        _activate(env)
        env.close()


def _proc_cpu(pid: int) -> float:
    """CPU seconds (user + system) of a live process, from /proc (Linux)."""
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _total_cpu(env) -> float:
    """This process's CPU seconds plus those of the env's ParallelEnv workers, if any."""
    workers = getattr(env.base_env, "_workers", None) or []
    return time.process_time() + sum(_proc_cpu(w.pid) for w in workers)


def _throughput(make, steps: int) -> tuple[float, float, int]:
    """(env steps/s wall, CPU ms per env step over all processes, number of envs)."""
    env = make()
    td = env.reset()
    acts = _actions(steps)
    for a in acts[:3]:  # warm-up
        td["action"] = a.expand(env.action_spec.shape)
        td = env.step_and_maybe_reset(td)[1]
    w0, c0 = time.perf_counter(), _total_cpu(env)
    for a in acts:
        td["action"] = a.expand(env.action_spec.shape)
        td = env.step_and_maybe_reset(td)[1]
    wall, cpu = time.perf_counter() - w0, _total_cpu(env) - c0
    batch = int(np.prod(env.batch_size)) if len(env.batch_size) else 1
    env.close()
    return batch * steps / wall, cpu / (batch * steps) * 1e3, batch


def bench_parallel(args) -> None:
    rows = []
    base = dict(image_size=args.size, history=args.history, settle_steps=args.settle)
    cases = [
        ("1 env, in process", dict(num_workers=1), None),
        ("ParallelEnv, 2 workers", dict(num_workers=2), None),
        ("ParallelEnv, 2 workers, LP_NUM_THREADS=1", dict(num_workers=2), "1"),
        ("1 env, render_mode='fast'", dict(num_workers=1, render_mode="fast"), None),
        ("ParallelEnv, 2 workers, render_mode='fast'", dict(num_workers=2, render_mode="fast"), None),
        ("1 env, render_mode='lowpoly'", dict(num_workers=1, render_mode="lowpoly"), None),
        ("ParallelEnv, 2 workers, render_mode='lowpoly'", dict(num_workers=2, render_mode="lowpoly"), None),
    ]
    for name, kw, lp in cases:
        old = os.environ.get("LP_NUM_THREADS")
        if lp is not None:
            os.environ["LP_NUM_THREADS"] = lp  # read by Mesa when a worker creates its GL context
        try:
            sps, cpu, batch = _throughput(
                lambda kw=kw: make_libero_env(args.suite, args.task, **base, **kw), args.steps
            )
        finally:
            if lp is not None:
                if old is None:
                    os.environ.pop("LP_NUM_THREADS")
                else:
                    os.environ["LP_NUM_THREADS"] = old
        rows.append([name, str(batch), f"{sps:.2f}", f"{cpu:.0f}", _load()])
        print(f"  {name}: {sps:.2f} env steps/s", flush=True)
    _table(
        f"Parallel scaling and the cheaper render modes, {args.size}x{args.size}, 2 cameras, history T={args.history}",
        ["setup", "envs", "env steps/s (wall)", "CPU ms per env step (all processes)", "machine load"],
        rows,
    )


def bench_reset(args) -> None:
    rows = []
    for name, kw in (
        ("hard reset (LIBERO default), 10 settle steps", dict(settle_steps=10)),
        ("hard reset, no settle steps", dict(settle_steps=0)),
        ("soft reset (hard_reset=False), 10 settle steps", dict(settle_steps=10, hard_reset=False)),
    ):
        env = make_libero_env(args.suite, args.task, image_size=args.size, **kw)
        env.reset()
        w0, c0 = time.perf_counter(), time.process_time()
        for _ in range(3):
            env.reset()
        rows.append([name, f"{(time.perf_counter() - w0) / 3:.2f}", f"{(time.process_time() - c0) / 3:.2f}"])
        env.close()
    _table(f"Reset cost, {args.size}x{args.size}, 2 cameras ({_load()})", ["reset", "wall s", "CPU s"], rows)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--suite", default="libero_spatial")
    p.add_argument("--task", type=int, default=0)
    p.add_argument("--size", type=int, default=128)
    p.add_argument("--history", type=int, default=4)
    p.add_argument("--steps", type=int, default=30, help="steps per measured segment")
    p.add_argument("--rounds", type=int, default=2, help="interleaved segments per env (step section)")
    p.add_argument("--frames", type=int, default=15, help="frames per render measurement")
    p.add_argument("--settle", type=int, default=10)
    p.add_argument("--vggt", action="store_true", help="also time the feature cache with a tiny VGGT encoder")
    p.add_argument("--sections", default="render,step,parallel,reset")
    args = p.parse_args()
    torch.set_num_threads(1)
    sections = args.sections.split(",")
    print(f"# env_throughput: {args.suite} task {args.task}, torch threads 1, {_load()}")
    if "render" in sections:
        bench_render(args)
    if "step" in sections:
        bench_step(args)
    if "parallel" in sections:
        bench_parallel(args)
    if "reset" in sections:
        bench_reset(args)


if __name__ == "__main__":
    main()
