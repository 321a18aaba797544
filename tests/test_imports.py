"""The package's import graph: no circle between files of `mpi_data/`, and `model/` stands below `train/`.

Every import counts: at the top of a file, inside a function (a lazy import is still a dependency) and under
`if TYPE_CHECKING:` (it runs nothing, but the file still depends on the other for its annotations). A package's
`__init__` importing its own submodules is the package's front, not a circle.
"""

from __future__ import annotations

import ast
import json
import os
import subprocess
import sys
from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[1] / "mpi_data"


def modules(package: Path = PACKAGE) -> dict[str, Path]:
    found = {}
    for path in package.rglob("*.py"):
        parts = path.relative_to(package.parent).with_suffix("").parts
        found[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = path
    return found


def import_graph(package: Path = PACKAGE) -> dict[str, set[str]]:
    mods = modules(package)

    def known(name: str) -> str | None:
        while name and name not in mods:
            name = name.rpartition(".")[0]
        return name or None

    graph: dict[str, set[str]] = {m: set() for m in mods}
    for mod, path in mods.items():
        tree = ast.parse(path.read_text())
        package = mod if path.name == "__init__.py" else mod.rpartition(".")[0]
        for node in ast.walk(tree):
            if not isinstance(node, (ast.Import, ast.ImportFrom)):
                continue
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            else:
                base = node.module or ""
                if node.level:
                    anchor = package.split(".")[:len(package.split(".")) - (node.level - 1)]
                    base = ".".join(anchor + ([base] if base else []))
                names = [f"{base}.{a.name}" for a in node.names]
            for name in names:
                target = known(name)
                own_front = path.name == "__init__.py" and target and target.startswith(mod + ".")
                if target and target != mod and not own_front:
                    graph[mod].add(target)
    return graph


def circles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    found: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        for w in graph[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                found.append(sorted(component))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return found


def test_the_graph_sees_lazy_relative_and_package_imports():
    graph = import_graph()
    assert "mpi_data.model.checkpoint" in graph["mpi_data.model.api"]  # `from .checkpoint import ...`
    assert "mpi_data.autolabel.local" in graph["mpi_data.autolabel.captioners"]  # inside a function
    assert "mpi_data.synth.plan" in graph["mpi_data.synth.config"]  # inside a function


def test_the_graph_sees_imports_under_type_checking(tmp_path):
    """A circle closed by an annotation-only import (the shape synth/config.py and synth/plan.py once had)."""
    package = tmp_path / "mpi_data"
    package.mkdir()
    (package / "__init__.py").write_text("")
    (package / "config.py").write_text("def check():\n    from mpi_data.plan import build\n")
    (package / "plan.py").write_text(
        "from typing import TYPE_CHECKING\n\nif TYPE_CHECKING:\n    from mpi_data.config import Config\n"
    )
    graph = import_graph(package)
    assert graph == {"mpi_data": set(), "mpi_data.config": {"mpi_data.plan"}, "mpi_data.plan": {"mpi_data.config"}}
    assert circles(graph) == [["mpi_data.config", "mpi_data.plan"]]


def test_a_circle_is_found():
    assert circles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]


def test_no_import_circle_between_files_of_the_package():
    assert circles(import_graph()) == []


LONG_FILES = {"mpi_data/model/official.py": "the official network in one file, as the official code's module holds it"}
"""Files of the package allowed over 500 lines, each with its reason."""


def test_no_file_of_the_package_is_over_500_lines_without_a_reason():
    long = {str(p.relative_to(PACKAGE.parent)) for p in PACKAGE.rglob("*.py") if len(p.read_text().splitlines()) > 500}
    assert long == set(LONG_FILES)


def test_model_imports_nothing_from_train():
    graph = import_graph()
    upward = {m: sorted(t for t in ts if t.startswith("mpi_data.train"))
              for m, ts in graph.items() if m.startswith("mpi_data.model")}
    assert {m: ts for m, ts in upward.items() if ts} == {}


# ---- what a command imports ------------------------------------------------------------------------------------------

HEAVY = ("torch", "transformers", "ray", "matplotlib", "mujoco", "wandb", "metaworld", "tensorboard", "fiftyone",
         "pycocotools", "playwright")
"""Libraries that cost seconds to import: only a command that runs their code may import them."""

_RUN_COMMANDS = """
import json, sys
import typer.main

import cli

HEAVY = set(sys.argv[1].split(","))
commands = json.loads(sys.argv[2])


def help_lines(group, prefix):
    for name, sub in sorted(group.commands.items()):
        yield [*prefix, name, "--help"]
        if hasattr(sub, "commands"):
            yield from help_lines(sub, [*prefix, name])


if commands == "help":
    commands = [["--version"], ["--help"], *help_lines(typer.main.get_command(cli.app), [])]
report = []
for args in commands:
    try:
        cli.app(args=args, prog_name="mpi-data")
        code = 0
    except SystemExit as e:
        code = e.code
    heavy = sorted({m.split(".")[0] for m in sys.modules} & HEAVY)
    report.append({"args": args, "exit": code, "heavy": heavy})
print("REPORT " + json.dumps(report))
"""


def run_commands(commands, cwd: Path, script: str = _RUN_COMMANDS) -> list[dict]:
    """Each command's exit status and the heavy libraries imported once it has run, all in one fresh process."""
    res = subprocess.run([sys.executable, "-c", script, ",".join(HEAVY), json.dumps(commands)], cwd=cwd,
                         capture_output=True, text=True, timeout=600,
                         env={**os.environ, "PYTHONPATH": str(PACKAGE.parent)})
    lines = [line for line in res.stdout.splitlines() if line.startswith("REPORT ")]
    assert res.returncode == 0 and lines, res.stderr[-3000:]
    return json.loads(lines[-1].removeprefix("REPORT "))


def test_version_help_and_every_commands_help_import_no_heavy_library(tmp_path):
    report = run_commands("help", tmp_path)
    assert len(report) > 10 and {r["exit"] for r in report} == {0}, report
    assert [r for r in report if r["heavy"]] == []


def test_synth_ingest_validate_inspect_and_coco_export_import_no_heavy_library(tmp_path):
    root, build = tmp_path / "root", tmp_path / "build"
    commands = [["synth", str(root), "--num-videos", "2", "--seconds", "40", "--width", "320", "--height", "240"],
                ["ingest", str(root), str(tmp_path / "manifest"), "--manifest-only"],
                ["ingest", str(root), str(build), "--workers", "1"],
                ["validate", str(build)],
                ["inspect", str(build), "--n", "4", "--out", str(tmp_path / "sheet.png")],
                ["export", str(build), str(tmp_path / "coco"), "--format", "coco"]]
    report = run_commands(commands, tmp_path)
    assert [r["exit"] for r in report] == [0] * len(commands), report
    assert (root / "synth_truth.json").is_file() and (tmp_path / "manifest" / "index.json").is_file()
    assert sorted(p.name for p in (build / "wds").iterdir()) == ["train-000000.tar"]
    assert (tmp_path / "sheet.png").stat().st_size > 0 and (tmp_path / "coco" / "train" / "trans" / "labels.json").is_file()
    assert [(r["args"][0], r["heavy"]) for r in report if r["heavy"]] == []


def test_the_command_check_sees_a_heavy_import(tmp_path):
    """The checks above can fail: a command run after torch was imported is reported with it."""
    script = _RUN_COMMANDS.replace("import cli\n", "import cli\nimport torch\n")
    report = run_commands([["--version"]], tmp_path, script)
    assert report[0]["exit"] == 0 and report[0]["heavy"] == ["torch"]
