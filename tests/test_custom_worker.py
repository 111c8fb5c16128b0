"""The README's custom worker (not RL) runs as written against a real server and learns."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def readme_worker() -> str:
    text = (ROOT / "README.md").read_text()
    section = text.split("## Writing a custom worker", 1)[1]
    return re.search(r"```python\n(.*?)```", section, re.S).group(1)


def test_readme_custom_worker_learns(make_server):
    code = readme_worker()
    assert len(code.strip().splitlines()) <= 40
    s = make_server(workers=1, aggregator="avg", optimizer="sgd", lr=0.1)
    out = subprocess.run([sys.executable, "-c", code.replace("localhost:50051", s.address)],
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    w = s.call(lambda: s.core.model.tensors["w"].detach().numpy().copy())
    assert abs(w - [2.0, -3.0, 0.5]).max() < 0.05, w
    assert s.call(lambda: s.core.version) == 200
    assert "learned" in out.stdout
