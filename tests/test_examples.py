"""README's minimal example is ``examples/minimal.py`` verbatim, and it runs: it prints the success
rate of its 1024 EKF-PBVS episodes, which with 1 px synthetic noise is nearly all of them."""

import pathlib
import re
import subprocess
import sys

import pytest

pytestmark = pytest.mark.slow

ROOT = pathlib.Path(__file__).resolve().parents[1]
EXAMPLE = ROOT / "examples" / "minimal.py"


def test_readmes_minimal_example_is_the_example_file_without_its_docstring():
    blocks = re.findall(r"```python\n(.*?)```", (ROOT / "README.md").read_text(), re.S)
    code = EXAMPLE.read_text()
    body = code.split('"""', 2)[2].lstrip("\n")  # the file less its module docstring
    assert body in blocks


def test_the_minimal_example_prints_its_success_rate():
    r = subprocess.run([sys.executable, str(EXAMPLE)], capture_output=True, text=True,
                       timeout=600, cwd=ROOT)  # fmt: skip
    assert r.returncode == 0, r.stderr[-2000:]
    m = re.fullmatch(r"EKF-PBVS on the gear: ([\d.]+) % of 1024 episodes ended within 0\.1 "
                     r"diameters \(ADD\); median final error ([\d.]+) mm\n", r.stdout)  # fmt: skip
    assert m, r.stdout
    assert float(m.group(1)) >= 90.0 and 0.0 < float(m.group(2)) < 10.0
