"""The layering of DESIGN.md section 5, enforced."""

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = ("controller", "estimation", "hardware", "trajectories")
DEPENDENCIES = {"serial", "rerun", "mujoco", "osqp", "casadi", "ruckig", "numpy", "scipy",
                "vqf", "h5py", "cobs", "tqdm", "matplotlib"}


def test_import_linter_contracts_hold():
    exe = Path(sys.executable).parent / "lint-imports"
    out = subprocess.run([str(exe)], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stdout + out.stderr
    assert "broken" not in out.stdout.lower() or " 0 broken" in out.stdout.lower()


def test_no_module_is_named_after_a_dependency():
    bad = [p for pkg in PACKAGES for p in (ROOT / pkg).rglob("*.py") if p.stem in DEPENDENCIES]
    assert not bad, f"modules named after dependencies: {bad}"


def test_only_telemetry_imports_rerun():
    users = []
    for pkg in PACKAGES:
        for p in (ROOT / pkg).rglob("*.py"):
            text = p.read_text()
            if "import rerun" in text or "from rerun" in text:
                users.append(p.relative_to(ROOT).as_posix())
    assert set(users) <= {"controller/telemetry.py"}, users
