"""Every ```python block in docs/ and the README runs as written (from the repository root); the
README opens with the two commands (install + main job, tests) and `.ci/run` runs that test command."""

from __future__ import annotations

import re
import runpy
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
BLOCKS = [
    pytest.param(code, id=f"{path.name}:{i}")
    for path in [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
    for i, code in enumerate(re.findall(r"```python\n(.*?)```", path.read_text(), flags=re.S))
]


@pytest.mark.parametrize("code", BLOCKS)
def test_doc_example_runs(code, tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(ROOT)
    script = tmp_path / "example.py"
    script.write_text(code)
    runpy.run_path(str(script), run_name="__main__")
    capsys.readouterr()


def test_readme_opens_with_install_and_main_job_then_the_ci_test_command():
    text = (ROOT / "README.md").read_text()
    first = re.search(r"```bash\n(.*?)```", text, flags=re.S).group(1).strip().splitlines()
    assert len(first) == 2, first
    install, tests = first
    assert install.startswith("python3 -m venv .venv") and "torch==2.14.1" in install
    assert install.endswith("-m helsa_torchrl.train +experiment=quickstart")
    ci = (ROOT / ".ci" / "run").read_text()
    assert tests in ci, f"{tests!r} is not what .ci/run runs"
