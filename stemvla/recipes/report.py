"""Lay evaluation results out as the paper's tables: suites (Table 2), ablation (Table 3),
instruction following and LIBERO-PRO robustness.

``python -m stemvla.recipes.report <run dir or results.json> ... [out=docs/results/tables.md]`` (or
``stemvla-report``) reads every ``results.json`` that ``evaluate`` / ``offline_bc`` wrote under the given paths (not the
periodic evaluations) and prints four markdown tables. A results file says which suite, policy
variant (actor, 4D history, FSGWP), training seed and protocol (instruction mode, perturbation) it
measured; runs of the same cell (seeds) are pooled: their successes and episodes add up, and the
cell shows the pooled rate, its 95% Wilson interval and how many runs it holds. Policies of one
actor trained on different budgets (demos per task, steps) or sampled with different settings
(``actor.timestep_spacing=trailing``, fewer steps) get rows of their own, labelled by what differs. Cells nobody measured stay empty: nothing is filled
in from the paper, whose numbers get their own row. Where an instruction mode or a perturbation was
evaluated on fewer init states, the standard cell also gives its score on those.

Example:
    >>> cell = Cell()
    >>> cell.add({"successes": 45, "episodes": 50})
    >>> cell.add({"successes": 40, "episodes": 50})
    >>> cell.text()
    '85.0% [76.7, 90.7] (2 runs)'
    >>> half = Cell()
    >>> for k in (25, 20):  # one checkpoint evaluated in two halves of its init states
    ...     half.add({"successes": k, "episodes": 25, "checkpoint": "runs/a/checkpoints/step_0005000"})
    >>> half.text()
    '90.0% [78.6, 95.7]'
    >>> # python -m stemvla.recipes.report runs/goal-suite runs/object-suite out=tables.md
"""

from __future__ import annotations

import json
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from stemvla._io import atomic_write_text
from stemvla.configs import cli
from stemvla.configs.cli import ConfigError
from stemvla.evaluation import PERTURBATIONS, wilson_interval
from stemvla.recipes.common import RunError, run_cli

SUITE_COLUMNS = {
    "libero_spatial": "Spatial",
    "libero_object": "Object",
    "libero_goal": "Goal",
    "libero_10": "Long",
}
# arXiv 2602.23721, Tables 2 and 3 (GPU, pretrained encoders, LIBERO-90 pre-training)
PAPER = {
    "intact": {"libero_spatial": 96.0, "libero_object": 96.0, "libero_goal": 92.0, "libero_10": 86.0},
    "no 4D history": {"libero_spatial": 91.5, "libero_object": 92.0, "libero_goal": 90.5, "libero_10": 83.5},
    "no FSGWP": {"libero_spatial": 76.5, "libero_object": 78.0, "libero_goal": 72.0, "libero_10": 67.0},
}
SUITE_TASKS = 10
VARIANTS = ("intact", "no 4D history", "no FSGWP", "no 4D history, no FSGWP")


@dataclass
class Cell:
    """Pooled successes / episodes of the runs of one table cell."""

    successes: int = 0
    episodes: int = 0
    tasks: set[str] = field(default_factory=set)
    checkpoints: list[str | None] = field(default_factory=list)
    detail: list[tuple[int, int, bool]] | None = field(default_factory=list)
    """(task, init state, success) of every episode; ``None`` once a results file lacks them."""

    def add(self, summary: dict[str, Any]) -> None:
        self.successes += int(summary["successes"])
        self.episodes += int(summary["episodes"])
        self.tasks |= set(summary.get("tasks", {}))
        self.checkpoints.append(summary.get("checkpoint"))
        episodes = summary.get("episodes_detail")
        if episodes is None or self.detail is None:
            self.detail = None
        else:
            self.detail += [
                (int(e["task_id"]), int(e["init_state_id"]), bool(e["success"])) for e in episodes
            ]

    @property
    def init_states(self) -> set[tuple[int, int]]:
        """The (task, init state) pairs this cell's episodes started from (empty without the detail)."""
        return {(t, i) for t, i, _ in self.detail or ()}

    def on(self, pairs: set[tuple[int, int]]) -> str:
        """This cell's successes / episodes on the given (task, init state) pairs only, so that a cell
        measured on every init state can be read against one measured on a few; empty where the cell's
        episodes are those pairs already, or its results files lack the episode detail.

        Example:
            >>> c = Cell()
            >>> c.add({"successes": 1, "episodes": 2, "episodes_detail": [
            ...     {"task_id": 0, "init_state_id": 0, "success": True},
            ...     {"task_id": 0, "init_state_id": 1, "success": False}]})
            >>> c.on({(0, 0)})
            '1/1 on the init states'
        """
        if self.detail is None or not pairs or pairs == self.init_states:
            return ""
        same = [ok for t, i, ok in self.detail if (t, i) in pairs]
        return f"{sum(same)}/{len(same)} on the init states" if same else ""

    @property
    def runs(self) -> int:
        """Distinct checkpoints: an evaluation split over several results files (init-state halves)
        is one run; a file that names no checkpoint counts as its own."""
        named = {c for c in self.checkpoints if c is not None}
        return len(named) + sum(c is None for c in self.checkpoints)

    @property
    def rate(self) -> float:
        return self.successes / max(self.episodes, 1)

    def text(self) -> str:
        if not self.runs:
            return ""
        lo, hi = wilson_interval(self.successes, self.episodes)
        runs = f" ({self.runs} runs)" if self.runs > 1 else ""
        # a suite cell over fewer tasks than the suite has says so (the four suites have 10 each)
        some = f" ({len(self.tasks)} of {SUITE_TASKS} tasks)" if 0 < len(self.tasks) < SUITE_TASKS else ""
        return f"{100 * self.rate:.1f}% [{100 * lo:.1f}, {100 * hi:.1f}]{runs}{some}"


@dataclass
class Result:
    """One results file, with what places it in a table."""

    path: Path
    summary: dict[str, Any]
    suite: str = field(init=False)
    variant: str = field(init=False)
    actor: str = field(init=False)
    instruction: str = field(init=False)
    perturbation: str = field(init=False)
    sampler: dict[str, str] = field(init=False)
    training: dict[str, str] = field(init=False)

    def __post_init__(self) -> None:
        s, p = self.summary, self.summary.get("protocol", {})
        config = _run_config(self.path)  # read once: the variant (old files) and the training budget
        policy = s.get("policy") or _policy_from_run(config)
        self.suite = str(s["suite"])
        self.actor = str(policy.get("actor", "?"))
        self.sampler = {k: str(v) for k, v in s.get("actor", {}).items() if k != "class"}
        self.training = _training_from_run(config)
        history, fsgwp = policy.get("use_history"), policy.get("use_fsgwp")
        self.variant = {
            (True, True): "intact",
            (False, True): "no 4D history",
            (True, False): "no FSGWP",
            (False, False): "no 4D history, no FSGWP",
        }.get((history, fsgwp), "unknown variant")
        self.instruction = str(p.get("instruction", "own"))
        self.perturbation = str(p.get("perturbation", ""))

    @property
    def standard(self) -> bool:
        return (
            self.instruction == "own"
            and not self.perturbation
            and not self.summary["protocol"].get("still_history")
        )


def _run_config(results_file: Path) -> dict[str, Any]:
    """The config of the run a results file measured: ``<run>.config.json`` beside a
    ``<run>.eval-*.json`` copy (docs/results), else the run directory's ``config.json`` above it;
    ``{}`` when neither is there."""
    name = results_file.name
    configs = [results_file.with_name(name.split(".eval")[0] + ".config.json")] if ".eval" in name else []
    configs += [parent / "config.json" for parent in results_file.parents]
    for config in configs:
        if config.is_file():
            return json.loads(config.read_text())
    return {}


def _policy_from_run(config: dict[str, Any]) -> dict[str, Any]:
    """The policy variant of a results file that does not record it (written before ``evaluate``
    did): from its run's config, else unknown."""
    if not config:
        return {}
    model = config.get("model", {})
    actor = model.get("actor", {})
    kind = actor.get("kind") if isinstance(actor, dict) else None
    return {
        "actor": kind or "?",
        "use_history": model.get("use_history"),
        "use_fsgwp": model.get("use_fsgwp"),
    }


def _training_from_run(config: dict[str, Any]) -> dict[str, str]:
    """The training budget in a run's config, e.g. ``{"demos": "20 demos", "steps": "5000 steps"}``
    (demos per task); ``{}`` without a config."""
    if "train" not in config:
        return {}
    data, optim = config["train"].get("data", {}), config["train"].get("optim", {})
    steps = optim.get("max_steps")
    return {
        "demos": f"{data.get('num_demos', '?')} demos",
        "steps": f"{steps} steps" if steps else f"{optim.get('epochs', '?')} epochs",
    }


def find_results(paths: Iterable[str | Path]) -> list[Result]:
    """Every ``results.json`` (or ``*.eval.json``, ``*.eval-<part>.json``) under ``paths`` (files or directories), periodic
    evaluations excluded."""
    found: list[Path] = []
    for raw in paths:
        path = Path(raw).expanduser()
        if path.is_file():
            found.append(path)
        elif path.is_dir():
            found += sorted(
                p
                for pattern in (
                    "results.json",
                    "*.eval.json",
                    "*.eval-*.json",
                )  # evaluate's; docs/results' copies
                for p in path.rglob(pattern)
                if "periodic_eval" not in p.parts
            )
        else:
            raise RunError(f"report: {path} does not exist (give run directories or results.json files)")
    results = []
    for path in found:
        try:
            summary = json.loads(path.read_text())
            results.append(Result(path, summary))
        except (json.JSONDecodeError, KeyError, TypeError) as exc:
            raise RunError(f"report: {path} is not an evaluation results file ({exc!r})") from exc
    if not results:
        raise RunError(f"report: no results.json under {[str(p) for p in paths]}")
    _label_settings(results)
    return results


def _label_settings(results: list[Result]) -> None:
    """Append to each actor name the training budget (demos per task, steps) and the sampler
    settings that differ between that actor's results, so that policies trained on different
    budgets, or one checkpoint sampled two ways, make rows of their own instead of one pooled cell
    (seeds still pool)."""
    by_actor: dict[str, list[Result]] = {}
    for r in results:
        by_actor.setdefault(r.actor, []).append(r)
    for group in by_actor.values():
        label = {id(r): "" for r in group}
        for key in ("demos", "steps"):
            if len({r.training.get(key, f"? {key}") for r in group}) > 1:
                for r in group:
                    label[id(r)] += f", {r.training.get(key, f'? {key}')}"
        keys = sorted({k for r in group for k in r.sampler})
        for k in (k for k in keys if len({r.sampler.get(k, "?") for r in group}) > 1):
            for r in group:
                label[id(r)] += f", {k}={r.sampler.get(k, '?')}"
        for r in group:
            r.actor += label[id(r)]


def _table(header: list[str], rows: list[list[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(row) + " |" for row in rows]
    return "\n".join(lines) + "\n"


def _average(cells: list[Cell]) -> str:
    """The mean of the suites' rates, only when every suite is measured on all its tasks (as the
    paper's Avg)."""
    if not cells or any(not c.runs or len(c.tasks) < SUITE_TASKS for c in cells):
        return ""
    return f"{100 * sum(c.rate for c in cells) / len(cells):.1f}%"


def suite_table(results: list[Result]) -> str:
    """Table 2: the intact policy per actor, one column per suite, plus the paper's row."""
    suites = list(SUITE_COLUMNS)
    cells: dict[str, dict[str, Cell]] = {}
    for r in results:
        if r.standard and r.variant == "intact" and r.suite in SUITE_COLUMNS:
            cells.setdefault(r.actor, {s: Cell() for s in suites})[r.suite].add(r.summary)
    rows = [
        [f"StemVLA ({actor})", *(row[s].text() for s in suites), _average(list(row.values()))]
        for actor, row in sorted(cells.items())
    ]
    paper = PAPER["intact"]
    rows.append(["paper (GPU, pretrained)", *(f"{paper[s]:.1f}%" for s in suites), "92.5%"])
    return _table(["policy", *SUITE_COLUMNS.values(), "Avg"], rows)


def ablation_table(results: list[Result]) -> str:
    """Table 3: intact / no 4D history / no FSGWP per suite and actor (paper's number in parentheses)."""
    suites = list(SUITE_COLUMNS)
    cells: dict[tuple[str, str], dict[str, Cell]] = {}
    for r in results:
        if r.standard and r.suite in SUITE_COLUMNS:
            cells.setdefault((r.variant, r.actor), {s: Cell() for s in suites})[r.suite].add(r.summary)
    rows = []
    for variant in VARIANTS:
        for (v, actor), row in sorted(cells.items()):
            if v == variant:
                paper = PAPER.get(variant, {})
                rows.append(
                    [
                        f"{variant} ({actor})",
                        *(
                            row[s].text() + (f" (paper {paper[s]:.1f})" if s in paper and row[s].runs else "")
                            for s in suites
                        ),
                    ]
                )
    return _table(["variant", *SUITE_COLUMNS.values()], rows)


def instruction_table(results: list[Result]) -> str:
    """Instruction following: own / swapped / blank instructions per suite, variant and actor."""
    modes = ("own", "swapped", "blank")
    cells: dict[tuple[str, str, str], dict[str, Cell]] = {}
    for r in results:
        if not r.perturbation:
            cells.setdefault((r.suite, r.variant, r.actor), {m: Cell() for m in modes})[r.instruction].add(
                r.summary
            )
    rows = [
        [suite, f"{variant} ({actor})", _against(row["own"], {m: row[m] for m in modes[1:]}), row["swapped"].text(),
         row["blank"].text()]
        for (suite, variant, actor), row in sorted(cells.items())
        if any(row[m].runs for m in ("swapped", "blank"))
    ]  # fmt: skip
    return _table(["suite", "policy", "own instruction", "swapped instruction", "blank instruction"], rows)


def _against(standard: Cell, others: dict[str, Cell]) -> str:
    """The standard cell's text, and its score on the init states each other cell of the row used
    where they differ from its own (a perturbation or an instruction mode is often measured on a few
    init states only), e.g. ``86.0% [77.9, 91.5]; 18/20 on the init states of blank``."""
    groups: dict[frozenset[tuple[int, int]], list[str]] = {}
    for name, cell in others.items():
        if cell.runs and cell.init_states:
            groups.setdefault(frozenset(cell.init_states), []).append(name)
    notes = [
        f"{on} of {', '.join(names)}" for pairs, names in groups.items() if (on := standard.on(set(pairs)))
    ]
    return "; ".join([standard.text(), *notes]) if standard.runs else ""


def robustness_table(results: list[Result]) -> str:
    """LIBERO-PRO: the standard protocol next to each perturbation, per suite, variant and actor."""
    columns = ("", *PERTURBATIONS)
    cells: dict[tuple[str, str, str], dict[str, Cell]] = {}
    for r in results:
        if r.instruction == "own":
            cells.setdefault((r.suite, r.variant, r.actor), {c: Cell() for c in columns})[r.perturbation].add(
                r.summary
            )
    rows = [
        [suite, f"{variant} ({actor})", _against(row[""], {c: row[c] for c in PERTURBATIONS}),
         *(row[c].text() for c in PERTURBATIONS)]
        for (suite, variant, actor), row in sorted(cells.items())
        if any(row[c].runs for c in PERTURBATIONS)
    ]  # fmt: skip
    header = ["suite", "policy", "standard", "swap (positions)", "lan (paraphrase)", "object", "task"]
    return _table(header, rows)


def report(results: list[Result]) -> str:
    """All four tables as one markdown text, with the files they were read from."""
    parts = [
        "## Suites (Table 2 protocol: one policy per suite, every task's init states)\n\n",
        suite_table(results),
        "\n## Ablation (Table 3)\n\n",
        ablation_table(results),
        "\n## Instruction following\n\n",
        instruction_table(results),
        "\n## LIBERO-PRO robustness\n\n",
        robustness_table(results),
        "\nRead from: " + ", ".join(f"`{r.path}`" for r in results) + "\n",
    ]
    return "".join(parts)


@dataclass
class ReportOptions:
    """The keys of ``report``'s command line."""

    out: str = ""
    """Also write the tables to this markdown file."""


ARGS = "<run dir or results.json> ... [out=FILE.md]"


def help_text() -> str:
    """``--help``: usage and the keys."""
    return cli.format_help(
        usage=cli.usage("report", "stemvla-report", ARGS),
        description=cli.description(__doc__),
        keys=cli.config_keys(ReportOptions()),
    )


def main(argv: list[str]) -> int:
    if cli.wants_help(argv):
        print(help_text())
        return 0
    with cli.prefixed("report"):
        line = cli.parse_command_line(argv, ReportOptions(), max_positionals=len(argv))
        options = cli.apply_overrides(ReportOptions(), line.overrides)
        if not line.positionals:
            raise ConfigError(f"expected run dirs or results.json files: {ARGS}")
    text = report(find_results(line.positionals))
    print(text)
    if options.out:
        atomic_write_text(Path(options.out), text)
        print(f"wrote {options.out}")
    return 0


def console_main() -> None:
    """The ``stemvla-report`` console script."""
    run_cli(main)


if __name__ == "__main__":
    console_main()
