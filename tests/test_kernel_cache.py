"""numba's cache of the compiled loop sees the files it calls into (tickjit.key_cache_on)."""
from __future__ import annotations

import os
import subprocess
import sys

from tests.conftest import ROOT


def test_the_compiled_loop_recompiles_when_a_file_it_calls_changes(tmp_path):
    """numba keys a cached function on its own file; tickjit.key_cache_on adds the files it calls into.

    Without it, a kind added to controller/kernel.py would not reach the cached run_block (same types).
    """
    (tmp_path / "callee.py").write_text("from tickjit import njit\n\n@njit\ndef f(x):\n    return x + 1\n")
    (tmp_path / "caller.py").write_text(
        "import pathlib\nfrom tickjit import njit\nimport callee\nfrom tickjit import key_cache_on\n\n"
        "@njit\ndef g(x):\n    return callee.f(x) * 10\n\n"
        "key_cache_on([g], [pathlib.Path(__file__).parent / 'callee.py'])\n")
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(tmp_path), str(ROOT)]))
    env.pop("RTHT_NO_JIT", None)

    def g():
        p = subprocess.run([sys.executable, "-c", "import caller; print(caller.g(1))"], capture_output=True, text=True,
                           env=env, cwd=tmp_path, timeout=120)
        assert p.returncode == 0, p.stderr
        return int(p.stdout)

    assert g() == 20
    (tmp_path / "callee.py").write_text("from tickjit import njit\n\n@njit\ndef f(x):\n    return x + 2\n")
    assert g() == 30 and g() == 30
    assert any(tmp_path.glob("__pycache__/caller.g-*.nbi"))          # and it is still cached
