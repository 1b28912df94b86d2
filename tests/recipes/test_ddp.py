"""DDP: ``torchrun --nproc-per-node 2 -m stemvla.recipes.offline_bc`` on CPU (gloo), ``tiny``, synthetic data."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest
from safetensors.torch import load_file


@pytest.mark.slow
def test_two_cpu_processes_agree(tmp_path: Path) -> None:
    cmd = [
        sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node", "2",
        "-m", "stemvla.recipes.offline_bc", "quick", "data.source=synthetic", "final_eval=false",
        "optim.max_steps=3", "optim.batch_size=4", "checkpoint_every=3", "val_every=3", "log.progress=false",
        "data.cache_features=false", f"out_dir={tmp_path}", "run_name=ddp", "device=cpu",
    ]  # fmt: skip
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONWARNINGS": "ignore"}
    proc = subprocess.Popen(
        cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True
    )
    try:
        _, stderr = proc.communicate(timeout=600)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)  # torchrun and both workers: no orphans left behind
        proc.communicate()
        raise
    assert proc.returncode == 0, stderr[-3000:]
    report = json.loads((tmp_path / "ddp" / "ddp_check.json").read_text())
    assert report["world_size"] == 2 and report["agree"], report
    assert report["checksums"][0] == report["checksums"][1]
    state = load_file(str(tmp_path / "ddp" / "checkpoints" / "step_0000003" / "model.safetensors"))
    assert state and all(v.isfinite().all() for v in state.values() if v.is_floating_point())
