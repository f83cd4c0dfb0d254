"""The README's Python example runs as written."""

import re
from pathlib import Path

README = Path(__file__).resolve().parents[1] / "README.md"


def test_readme_example_runs():
    blocks = re.findall(r"```python\n(.*?)```", README.read_text(), flags=re.DOTALL)
    assert blocks, "README has no python example"
    namespace: dict = {}
    exec(compile(blocks[0], str(README), "exec"), namespace)
    rollout = namespace["rollout"]
    # 2 envs x 8 steps of 2-D actions, dispatched from 4-step chunks
    assert tuple(rollout["action"].shape) == (2, 8, 2)
    memory = namespace["memory"]
    assert len(memory) == 0  # nothing is written without a commit


def test_ci_runs_the_readme_test_command():
    text = README.read_text()
    commands = re.findall(r"```bash\n(.*?)\n```", text, flags=re.DOTALL)
    ci = (README.parent / ".ci" / "run").read_text()
    assert any("pytest" in c and c.strip() in ci for c in commands)
