"""The README's library example runs as written and shows what it claims."""

import os
import re
import subprocess
import sys

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


@pytest.mark.long
def test_readme_example_runs_as_written():
    text = open(os.path.join(ROOT, "README.md")).read()
    blocks = re.findall(r"```python\n(.*?)```", text, flags=re.S)
    assert blocks, "README has no python example"
    out = subprocess.run([sys.executable, "-c", blocks[0]], capture_output=True, text=True,
                         timeout=300, cwd=ROOT)
    assert out.returncode == 0, out.stderr[-2000:]
    rewards = {}
    for m in re.finditer(r"q=([\d.]+) lambda=([\d.]+): mean reward ([-+\d.]+)", out.stdout):
        rewards[(float(m.group(1)), float(m.group(2)))] = float(m.group(3))
    assert len(rewards) == 12
    # the quantile label steers value: at lambda = 1, q = 1.0 beats q = 0.5 clearly
    assert rewards[(1.0, 1.0)] > rewards[(0.5, 1.0)] + 0.3
