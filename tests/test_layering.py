"""The package's layering: the blocks are a leaf, and ``import stemvla`` stays light.

``stemvla.modules`` may import ``stemvla.keys``, ``stemvla._checks``, torch, tensordict and
transformers, nothing else of StemVLA; the policy, data, env, loss, training and recipe layers sit
above it. The library packages the recipes are built from (``stemvla.training``, ``stemvla.rl``,
``stemvla.evaluation``) never import the recipes.
"""

from __future__ import annotations

import ast
import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
import torch

from stemvla import keys

ROOT = Path(__file__).resolve().parents[1]
MODULES = ROOT / "stemvla" / "modules"
SIMULATOR_AND_DATA = ("h5py", "mujoco", "robosuite", "libero")
ABOVE_THE_BLOCKS = (
    "stemvla.data",
    "stemvla.envs",
    "stemvla.evaluation",
    "stemvla.objectives",
    "stemvla.recipes",
    "stemvla.training",
    "stemvla.configs",
    "stemvla.policy",
    "stemvla.normalize",
)

# Refuses to load a blocked module (or its submodules), then builds the `tiny` preset's
# blocks from stemvla.modules alone, seeded as make_stemvla builds them, and runs them end to end.
BLOCKS_ONLY = """
import importlib.abc, importlib.util, json, sys

BLOCKED = {blocked!r}

class Refuse(importlib.abc.MetaPathFinder, importlib.abc.Loader):
    # a probe (importlib.util.find_spec, as tensordict does for h5py) passes; executing the module fails
    def find_spec(self, name, path=None, target=None):
        if any(name == b or name.startswith(b + ".") for b in BLOCKED):
            return importlib.util.spec_from_loader(name, self)
        return None

    def create_module(self, spec):
        return None

    def exec_module(self, module):
        raise ImportError(f"layering: {{module.__name__}} was imported")

sys.meta_path.insert(0, Refuse())

import types
import torch
from tensordict.nn import TensorDictSequential
import stemvla.modules as M
from stemvla import keys
from stemvla.modules.vggt import DinoV2Config
from stemvla.synthetic import synthetic_batch

torch.set_num_threads(1)
torch.manual_seed(0)
d = 32
agg = M.VGGTAggregatorConfig.tiny(embed_dim=16, num_heads=2, depth=2,
                                  patch_embed=DinoV2Config(depth=1, num_heads=2))
geometry = M.VGGTFeaturesNet(M.VGGTAggregator(agg), image_size=28)
decoder = dict(hidden_size=d, width=32, depth=1, num_heads=2)
encoder = TensorDictSequential(
    M.HistoryEncoder(M.VideoFormerConfig(in_dim=geometry.out_dim, dim=d, depth=1, heads=2, dim_head=16,
                                         latents_per_frame=2, max_frames=8), geometry),
    M.TextEncoder(M.TextEncoderConfig(out_dim=d, hidden_size=32, num_layers=1, num_heads=2,
                                      intermediate_size=64, max_length=32)),
    M.StateEncoder(M.StateEncoderConfig(out_dim=d, state_dim=8, token_dim=16, heads=2, mlp_hidden=32)),
    M.ImageEncoder(M.ImageEncoderConfig(out_dim=d, image_size=32, patch_size=16, hidden_size=32, num_layers=1,
                                        num_heads=2, intermediate_size=64, num_latents=2, resampler_depth=1,
                                        resampler_heads=2, resampler_dim_head=16)),
    M.StemBackbone(M.StemBackboneConfig(hidden_size=d, num_layers=2, num_heads=2, num_action_queries=2,
                                        history_tokens_per_frame=2, max_positions=128),
                   history_key=keys.TOKENS_HISTORY),
)
blocks = torch.nn.ModuleDict(dict(  # built in make_stemvla's order: heads, then the actor
    encoder=encoder,
    geometry_head=M.FutureGeometryHead(M.ForesightDecoderConfig(**decoder), geometry.num_tokens,
                                       geometry.out_dim),
    image_head=M.FutureImageHead(M.ForesightDecoderConfig(**decoder), 16, 8),
))
blocks["actor"] = M.DiTActor(d, 4, 7, 2, hidden_dim=32, depth=1, num_heads=2, num_inference_steps=10,
                             clip_sample=1.5, num_train_steps=100)
blocks["geometry_encoder"] = geometry
sizes = types.SimpleNamespace(camera_size=32, history_len=2, state_dim=8, chunk_size=4, action_dim=7)
td = blocks["encoder"](synthetic_batch(sizes, batch_size=2))
blocks["geometry_head"](td)
blocks["image_head"](td)
chunk = blocks["actor"](td, seed=0)[keys.ACTION_CHUNK]
state = {{k: [list(v.shape), float(v.double().sum())] for k, v in blocks.state_dict().items()}}
print(json.dumps({{"chunk": list(chunk.shape), "state": state}}))
"""


def _run(code: str) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if k != "MUJOCO_GL"}
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT), env.get("PYTHONPATH", "")])
    return subprocess.run(
        [sys.executable, "-c", textwrap.dedent(code)], capture_output=True, text=True, env=env, timeout=600
    )


def test_blocks_build_and_run_without_any_layer_above_them():
    proc = _run(BLOCKS_ONLY.format(blocked=ABOVE_THE_BLOCKS + SIMULATOR_AND_DATA))
    assert proc.returncode == 0, proc.stderr[-3000:]
    out = json.loads(proc.stdout.strip().splitlines()[-1])
    assert out["chunk"] == [2, 4, 7]
    # the same blocks, seeded alike, as make_stemvla("tiny") builds: identical weights
    from stemvla import make_stemvla

    torch.manual_seed(0)
    policy = make_stemvla("tiny")
    expected = {
        k: [list(v.shape), float(v.double().sum())]
        for k, v in policy.state_dict().items()
        if not k.startswith(("action_normalizer.", "state_normalizer."))
    }
    assert out["state"] == expected


def test_import_stemvla_loads_no_simulator_nor_data_layer():
    proc = _run(
        """
        import json, os, sys
        import stemvla
        light = sorted(m for m in sys.modules if m.startswith("stemvla"))
        from stemvla import keys, make_stemvla
        make_stemvla("tiny")
        heavy = sorted(m for m in sys.modules if m.split(".")[0] in ("h5py", "mujoco", "robosuite", "libero"))
        layers = sorted(m for m in sys.modules if m.startswith(("stemvla.data", "stemvla.envs", "stemvla.recipes")))
        print(json.dumps({"light": light, "heavy": heavy, "layers": layers, "gl": os.environ.get("MUJOCO_GL")}))
        """
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    out = json.loads(proc.stdout.strip().splitlines()[-1])
    assert out == {"light": ["stemvla"], "heavy": [], "layers": [], "gl": None}


def _stemvla_imports(path: Path) -> list[tuple[int, str]]:
    """``(line, module)`` for every import of a ``stemvla`` module in ``path`` (also inside functions)."""
    found = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            found += [(node.lineno, a.name) for a in node.names if a.name.split(".")[0] == "stemvla"]
        elif isinstance(node, ast.ImportFrom):
            if node.level:  # relative: inside stemvla.modules
                found.append((node.lineno, "stemvla.modules." + (node.module or "")))
            elif node.module == "stemvla":
                found += [(node.lineno, f"stemvla.{a.name}") for a in node.names]
            elif node.module and node.module.split(".")[0] == "stemvla":
                found.append((node.lineno, node.module))
    return found


def test_import_stemvla_training_loads_no_simulator_nor_recipe():
    proc = _run(
        """
        import json, sys
        import stemvla.training
        heavy = sorted(m for m in sys.modules if m.split(".")[0] in ("h5py", "mujoco", "robosuite", "libero"))
        layers = sorted(m for m in sys.modules if m.startswith(("stemvla.data", "stemvla.envs", "stemvla.recipes")))
        print(json.dumps({"heavy": heavy, "layers": layers}))
        """
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    out = json.loads(proc.stdout.strip().splitlines()[-1])
    assert out == {"heavy": [], "layers": []}


LIBRARY_BELOW_THE_RECIPES = ("training", "rl", "evaluation")


@pytest.mark.parametrize("package", LIBRARY_BELOW_THE_RECIPES)
def test_library_packages_never_import_the_recipes(package: str):
    bad = [
        f"{path.name}:{line}: {module}"
        for path in sorted((ROOT / "stemvla" / package).glob("*.py"))
        for line, module in _stemvla_imports(path)
        if module == "stemvla.recipes" or module.startswith("stemvla.recipes.")
    ]
    assert not bad, f"stemvla.{package} sits below the recipes; it imports " + ", ".join(bad)


def test_modules_import_only_keys_checks_and_each_other():
    allowed = ("stemvla.keys", "stemvla._checks", "stemvla.modules")
    bad = [
        f"{path.relative_to(MODULES)}:{line}: {module}"
        for path in sorted(MODULES.rglob("*.py"))
        for line, module in _stemvla_imports(path)
        if not any(module == a or module.startswith(a + ".") for a in allowed)
    ]
    assert not bad, "stemvla.modules must be a leaf; it imports " + ", ".join(bad)


def test_chain_actor_uses_only_the_actors_public_api():
    tree = ast.parse((MODULES / "actors" / "chain.py").read_text())
    chain = next(n for n in tree.body if isinstance(n, ast.ClassDef) and n.name == "ChainActor")
    private = [
        f"line {n.lineno}: {ast.unparse(n)}"
        for n in ast.walk(chain)
        if isinstance(n, ast.Attribute)
        and n.attr.startswith("_")
        and not n.attr.startswith("__")
        and not (isinstance(n.value, ast.Name) and n.value.id in ("self", "new"))
    ]
    assert not private, private


def test_keys_match_torchrls_vla_schema():
    from torchrl.data import vla

    for ours, theirs in keys.TORCHRL_SCHEMA.items():
        assert getattr(keys, ours) == getattr(vla, theirs), ours
