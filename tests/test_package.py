"""Package hygiene: the planner never imports torch, and its public names resolve."""
import subprocess
import sys

import mvpnav_jax


def test_mvpnav_jax_does_not_import_torch():
    code = "import sys, mvpnav_jax; print('torch' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"


def test_public_names_resolve():
    for name in mvpnav_jax.__all__:
        assert getattr(mvpnav_jax, name) is not None, name
