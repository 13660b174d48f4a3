"""The README's example is a contract: run it as written."""

import re
from pathlib import Path

README = Path(__file__).resolve().parents[1] / "README.md"


def test_readme_example_runs():
    blocks = re.findall(r"```python\n(.*?)```", README.read_text(), flags=re.S)
    assert blocks, "the README has no python example"
    exec(compile(blocks[0], str(README), "exec"), {})


def test_readme_test_command_is_what_ci_runs():
    commands = re.findall(r"```bash\n(.*?)```", README.read_text(), flags=re.S)
    test_command = next(c.strip() for c in commands if "pytest" in c)
    assert test_command in (README.parent / ".ci" / "run").read_text()
