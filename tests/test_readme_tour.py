"""The README's API tour is examples/api_tour.py: run it, so the documented code cannot rot."""

import re
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_readme_embeds_the_tour_verbatim():
    readme = (ROOT / "README.md").read_text()
    tour = (ROOT / "examples" / "api_tour.py").read_text().rstrip()
    assert tour in readme


def test_api_tour_runs_and_the_law_stabilises(tmp_path):
    out = subprocess.run([sys.executable, str(ROOT / "examples" / "api_tour.py")], cwd=tmp_path,
                         capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr[-2000:]
    assert "optimal CLARABEL" in out.stdout
    row = re.search(r"^\s*pf\s+([\d.]+)\s+\S+\s+([\d.]+)\s+\S+\s+([\d.]+)", out.stdout, re.M)
    assert row is not None, out.stdout
    ratio, stabilised = float(row.group(2)), float(row.group(3))
    # Judged against the grid-HJB optimum on the same noise (outside truth): near-optimal and stabilising.
    assert ratio < 1.10 and stabilised >= 99.0, out.stdout
    assert (tmp_path / "u.safetensors").exists() and (tmp_path / "u.pt2").exists()
    # the last two lines print the same law: loaded from safetensors, and run as the exported program
    loaded, exported = out.stdout.strip().splitlines()[-2:]
    assert loaded == exported, (loaded, exported)
