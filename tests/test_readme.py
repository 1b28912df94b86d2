"""The README's "compose your own VLA" example runs exactly as written, and its commands match CI."""

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
README = (ROOT / "README.md").read_text()


def _blocks(lang: str) -> list[str]:
    return re.findall(rf"```{lang}\n(.*?)```", README, flags=re.S)


def test_compose_example_runs():
    blocks = _blocks("python")
    assert blocks, "README has no python example"
    namespace: dict = {}
    exec(compile(blocks[0], "README.md", "exec"), namespace)  # noqa: S102
    assert namespace["chunk"].shape[-1] == 7
    assert namespace["tokens"].shape[-2:] == (1, 32)


def test_ci_runs_the_readme_test_command():
    test_cmd = _blocks("bash")[1].strip()
    ci = (ROOT / ".ci" / "run").read_text().splitlines()
    assert test_cmd in ci, f"CI must call exactly the README test command {test_cmd!r}"
