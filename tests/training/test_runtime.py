"""Run runtime (stemvla.training.runtime): the evaluation device, free cores, the fused optimizer test."""

from __future__ import annotations

import subprocess
import sys
import time

import pytest
import torch

from stemvla.configs.train import EvalConfig
from stemvla.training import RunError, busy_cores, fused_adamw_ok, resolve_eval_device


def test_eval_device_defaults_to_the_training_device_when_available(monkeypatch) -> None:
    assert EvalConfig().device == "auto"
    cpu = torch.device("cpu")
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    assert resolve_eval_device("auto", "cuda:0") == cpu  # trained on a GPU, evaluated where there is none
    assert resolve_eval_device("auto", None) == cpu and resolve_eval_device("auto", "auto") == cpu
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 2)
    assert resolve_eval_device("auto", "cuda:1") == torch.device("cuda", 1)
    assert resolve_eval_device("auto", "cuda:5") == torch.device("cuda", 0)  # that GPU is not here
    assert resolve_eval_device("auto", "cpu") == cpu  # trained on the CPU: stays there
    assert resolve_eval_device("cpu", "cuda:0") == cpu  # explicit wins
    assert resolve_eval_device("cuda:1") == torch.device("cuda", 1)
    with pytest.raises(RunError, match=r"eval.device='gpu': expected 'auto', 'cpu', 'cuda'"):
        resolve_eval_device("gpu")


def test_busy_cores_sees_a_spinning_process() -> None:
    spinner = subprocess.Popen([sys.executable, "-c", "while True: pass"])
    try:
        time.sleep(0.3)
        assert busy_cores(0.5) >= 0.7  # one core spins (plus whatever else runs)
    finally:
        spinner.kill()
        spinner.wait()


def test_fused_adamw_needs_float_parameters_on_cpu_or_cuda() -> None:
    assert fused_adamw_ok([torch.zeros(2, requires_grad=True)])
    assert not fused_adamw_ok([torch.zeros(2, device="meta", requires_grad=True)])
    assert not fused_adamw_ok([])
