"""The docs' examples run as written, so they cannot drift from the code.

Every ```python block of the README and docs/ runs through runpy, every ```bash / ```shell block in a
subprocess from the repository root (`python` / `.venv/bin/python` replaced by this interpreter),
except the blocks marked `<!-- slow -->` on the line before, which `SLOW` lists one by one (a test
checks the list against the marks). Links between the docs resolve, the README and the guides stay
short, and the README opens with the two commands (install + main job, tests) `.ci/run` runs.
"""

from __future__ import annotations

import os
import re
import runpy
import shlex
import subprocess
import sys
from pathlib import Path
from typing import NamedTuple

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOCS = [ROOT / "README.md", ROOT / "CHANGELOG.md", *sorted((ROOT / "docs").glob("*.md"))]
GUIDES_EXEMPT = {"experiments.md"}  # the record of what was not shipped: not a guide
SLOW_MARK = "<!-- slow -->"
FENCE = re.compile(r"^```(\w*)\n(.*?)^```", flags=re.S | re.M)
RUNNABLE = {"python": "python", "bash": "shell", "shell": "shell"}
LANGUAGES = {*RUNNABLE, "text"}  # a block in any other language would be skipped silently
PYTHON = re.compile(r"(?<![\w./-])(?:\.venv/bin/)?python3?(?=\s)")
SHELL_TIMEOUT_S = 120

# Every block marked slow, by file and index among that file's runnable blocks, with the reason.
SLOW = {
    "README.md:0": "installs the project and trains the quickstart (~12 minutes)",
    "README.md:2": "20 cases per scale, a smoke training run, a Table II run",
    "benchmarks.md:1": "needs POGEMA in its own venv and a git archive export",
    "benchmarks.md:2": "needs POGEMA in its own venv and a git archive export",
    "benchmarks.md:3": "the baselines at every Table I scale",
    "benchmarks.md:4": "PIBT at every Table I scale",
    "benchmarks.md:5": "LaCAM at every Table I scale",
    "benchmarks.md:6": "needs a trained upper level's run folder",
    "benchmarks.md:7": "a whole 400x400/800 episode",
    "benchmarks.md:8": "60 s of training per row",
    "benchmarks.md:9": "every agent of 600 maps",
    "benchmarks.md:10": "10,000 agents on a 1000x1000 map for 1,000 steps",
    "checkpoints.md:1": "checkpoint evaluations of 20 cases per scale",
    "evaluation.md:1": "240-400 scales, a folder placeholder, recordings",
    "evaluation.md:3": "the whole dense suite",
    "reproduction.md:1": "the reproduce runs (hours)",
    "reproduction.md:2": "100 cases at 240x240/288",
    "reproduction.md:3": "the dense suite with LaCAM, PIBT and a checkpoint",
    "training.md:1": "training runs",
    "training.md:2": "two training runs (~30 minutes)",
    "training.md:3": "resume, export and plot need a run; sweeps train",
    "training.md:4": "training on batched envs and Ray",
}


class Block(NamedTuple):
    id: str
    kind: str  # "python" or "shell"
    code: str
    slow: bool


def blocks(path: Path) -> list[Block]:
    """The runnable blocks of one markdown file, in order."""
    text = path.read_text()
    found = []
    for match in FENCE.finditer(text):
        lang = match.group(1)
        assert lang in LANGUAGES, f"{path.name}: a ```{lang} block would not be run"
        if lang not in RUNNABLE:
            continue
        before = text[: match.start()].rstrip("\n").rsplit("\n", 1)[-1].strip()
        found.append(Block(f"{path.name}:{len(found)}", RUNNABLE[lang], match.group(2), before == SLOW_MARK))
    return found


ALL = [block for path in DOCS for block in blocks(path)]
FAST = [pytest.param(block, id=block.id) for block in ALL if not block.slow]


@pytest.mark.parametrize("block", FAST)
def test_doc_example_runs(block, tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(ROOT)
    if block.kind == "python":
        script = tmp_path / "example.py"
        script.write_text(block.code)
        runpy.run_path(str(script), run_name="__main__")
        capsys.readouterr()
        return
    code = PYTHON.sub(shlex.quote(sys.executable), block.code)
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    done = subprocess.run(
        ["bash", "-euo", "pipefail", "-c", code],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=SHELL_TIMEOUT_S,
    )
    assert done.returncode == 0, (
        f"{block.id} exited {done.returncode}:\n{done.stdout[-3000:]}{done.stderr[-3000:]}"
    )


def test_slow_blocks_are_exactly_the_marked_ones():
    marked = {block.id for block in ALL if block.slow}
    assert marked == set(SLOW), (
        f"marked slow but not listed: {sorted(marked - set(SLOW))}; "
        f"listed but not marked: {sorted(set(SLOW) - marked)}"
    )
    for path in DOCS:  # a mark always sits right above a runnable block
        lines = path.read_text().splitlines()
        for i, line in enumerate(lines):
            if line.strip() == SLOW_MARK:
                assert i + 1 < len(lines) and re.match(r"```(python|bash|shell)$", lines[i + 1]), (
                    f"{path.name}:{i + 1}: {SLOW_MARK} not right above a runnable block"
                )


def test_shell_blocks_run_this_interpreter():
    code = "python -m x && .venv/bin/python -m y\nOMP_NUM_THREADS=1 python3 z.py  # benchmarks/python_x.py\n"
    exe = shlex.quote(sys.executable)
    assert PYTHON.sub(exe, code) == (
        f"{exe} -m x && {exe} -m y\nOMP_NUM_THREADS=1 {exe} z.py  # benchmarks/python_x.py\n"
    )


def slug(heading: str) -> str:
    """GitHub's anchor of a heading: lower case, punctuation dropped, spaces to hyphens."""
    return re.sub(r"[^\w\- ]", "", heading.strip().lower()).replace(" ", "-")


def anchors(path: Path) -> set[str]:
    text = FENCE.sub("", path.read_text())
    return {slug(h) for h in re.findall(r"^#+ (.+)$", text, flags=re.M)}


def test_links_between_docs_resolve():
    broken = []
    for path in DOCS:
        text = FENCE.sub("", path.read_text())
        for target in re.findall(r"\]\(([^)\s]+)\)", text):
            if re.match(r"[a-z]+:", target):  # http:, https:, mailto:
                continue
            file, _, anchor = target.partition("#")
            dest = (path.parent / file).resolve() if file else path
            if not dest.exists():
                broken.append(f"{path.name}: {target} (no such file)")
            elif anchor and dest.suffix == ".md" and anchor not in anchors(dest):
                broken.append(f"{path.name}: {target} (no such heading)")
    assert not broken, broken


def test_slug_follows_github():
    assert slug("The dense suite: the field's benchmark protocol") == (
        "the-dense-suite-the-fields-benchmark-protocol"
    )
    assert slug("Options") == "options"
    assert slug("Running, resuming, sweeping") == "running-resuming-sweeping"


def test_readme_and_guides_stay_short():
    assert len((ROOT / "README.md").read_text().splitlines()) <= 80
    guides = [p for p in (ROOT / "docs").glob("*.md") if p.name not in GUIDES_EXEMPT]
    assert sum(len(p.read_text().splitlines()) for p in guides) <= 1200


def test_readme_opens_with_install_and_main_job_then_the_ci_test_command():
    text = (ROOT / "README.md").read_text()
    first = re.search(r"```bash\n(.*?)```", text, flags=re.S).group(1).strip().splitlines()
    assert len(first) == 2, first
    install, tests = first
    assert install.startswith("python3 -m venv .venv") and "torch==2.14.1" in install
    assert install.endswith("-m helsa_torchrl.train +experiment=quickstart")
    ci = (ROOT / ".ci" / "run").read_text()
    assert tests in ci, f"{tests!r} is not what .ci/run runs"
