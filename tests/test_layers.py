"""The import layers (``.importlinter``): console > simulator > control > perception > values."""

import shutil
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_import_contracts_are_kept():
    exe = shutil.which("lint-imports", path=str(Path(sys.executable).parent))
    assert exe, "import-linter is a test dependency (pyproject [test])"
    r = subprocess.run([exe], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "0 broken" in r.stdout


def test_control_and_perception_never_name_the_simulator():
    paths = ["core/control", "core/needle", "core/segmentation", "core/alignment.py", "core/stereo.py",
             "core/perception.py"]
    hits = []
    for p in paths:
        for f in ([ROOT / p] if p.endswith(".py") else sorted((ROOT / p).rglob("*.py"))):
            for n, line in enumerate(f.read_text().splitlines(), 1):
                if "core.sim" in line or "core/sim" in line or "from core import sim" in line:
                    hits.append(f"{f.relative_to(ROOT)}:{n}: {line.strip()}")
    assert not hits, "\n".join(hits)
