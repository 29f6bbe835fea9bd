"""The set-up (bootstrap.py, which ./setup.sh, ./test.sh and run_system.py run): the interpreter check, the
headless-rendering library check with a library really missing, and the stamp that says when .venv is current.

The missing library is made missing for real: the check runs in a mount namespace (``unshare -m``, root) where
libEGL's file is covered by a bind mount of /dev/null, so that loading it fails as on a machine without it.
"""

from __future__ import annotations

import glob
import os
import shutil
import subprocess
import sys
import tempfile
from collections.abc import Iterator
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
BOOTSTRAP = REPO / "bootstrap.py"
EGL_COMMAND = "apt-get install -y libegl1 libgl1 libegl-mesa0 libgl1-mesa-dri"
SYSTEM_PYTHON = "/usr/bin/python3"  # readable by every user (the venv's interpreter may live under /root)

sys.path.insert(0, str(REPO))
import bootstrap  # noqa: E402


def libegl_file() -> str:
    out = subprocess.run(["ldconfig", "-p"], capture_output=True, text=True, check=True).stdout
    for line in out.splitlines():
        if line.strip().startswith("libEGL.so.1 ("):
            return os.path.realpath(line.rsplit("=>", 1)[1].strip())
    pytest.fail("libEGL.so.1 is not installed here: this test masks it to see the set-up's message")


def without_libegl(*cmd: str) -> list[str]:
    """``cmd`` in a mount namespace where libEGL.so.1 cannot be loaded."""
    return ["unshare", "-m", "sh", "-c", f'mount --bind /dev/null {libegl_file()} && exec "$@"', "sh", *cmd]


def other_python() -> str:
    """A Python 3 that is not 3.11 (the set-up must find python3.11 beside it, or say how to install it)."""
    for exe in sorted(glob.glob("/root/.pyenv/versions/3.1[023]*/bin/python3")) + sorted(
        glob.glob("/usr/bin/python3.1[023]")
    ):
        if bootstrap.python_version(exe) not in (None, (3, 11)):
            return exe
    pytest.fail("no Python 3 other than 3.11 on this machine: this test needs one")


@pytest.fixture
def shared_dir() -> Iterator[Path]:
    """A folder every user can read (tmp_path is private to root): for the check run as an unprivileged user."""
    path = Path(tempfile.mkdtemp(prefix="rm_setup_"))
    path.chmod(0o755)
    try:
        yield path
    finally:
        shutil.rmtree(path)


def test_missing_egl_library_as_root_names_the_apt_get_command():
    res = subprocess.run(
        without_libegl(SYSTEM_PYTHON, str(BOOTSTRAP), "--check"), capture_output=True, text=True, timeout=120
    )
    assert res.returncode == 2, res.stdout + res.stderr
    assert res.stderr.strip() == (
        f"set-up: error: headless rendering (MUJOCO_GL=egl) needs libEGL.so.1: install them with: {EGL_COMMAND}"
    )


def test_missing_egl_library_as_a_user_stops_with_the_sudo_command(shared_dir):
    shutil.copy(
        BOOTSTRAP, shared_dir / "bootstrap.py"
    )  # the full set-up, not --check: it stops at the libraries
    (shared_dir / "requirements.txt").write_text("pyyaml\n")
    cmd = ["setpriv", "--reuid=65534", "--regid=65534", "--clear-groups", SYSTEM_PYTHON, "bootstrap.py"]
    res = subprocess.run(without_libegl(*cmd), cwd=shared_dir, capture_output=True, text=True, timeout=120)
    assert res.returncode == 2, res.stdout + res.stderr
    assert "set-up [1/5] Python 3.11: " in res.stdout
    assert res.stderr.strip() == (
        "set-up: error: headless rendering (MUJOCO_GL=egl) needs EGL + Mesa, and libEGL.so.1 cannot be loaded: "
        f"install them with: sudo {EGL_COMMAND}"
    )
    assert not (shared_dir / ".venv").exists()
    # and with the library there, the same check passes
    res = subprocess.run(
        [SYSTEM_PYTHON, str(BOOTSTRAP), "--check"], capture_output=True, text=True, timeout=120
    )
    assert res.returncode == 0, res.stderr
    assert "libEGL.so.1, libGL.so.1, libEGL_mesa.so.0, swrast_dri.so load" in res.stdout


def test_library_fix_installs_only_as_root_with_apt_get():
    assert bootstrap.library_fix("egl", ["libEGL.so.1"], True, True) == ("install", EGL_COMMAND)
    action, text = bootstrap.library_fix("egl", ["libEGL.so.1"], False, True)
    assert action == "stop" and text.endswith(f"install them with: sudo {EGL_COMMAND}")
    action, text = bootstrap.library_fix("osmesa", ["libOSMesa.so.8|libOSMesa.so.6"], True, False)
    assert action == "stop" and "this system has no apt-get" in text and "libosmesa6" in text


def test_python_311_missing_gives_the_install_command(tmp_path):
    other = other_python()
    env = {"PATH": str(Path(other).parent)}  # no python3.11 anywhere on PATH
    res = subprocess.run(
        [other, str(BOOTSTRAP), "--check"], env=env, capture_output=True, text=True, timeout=120
    )
    assert res.returncode == 2, res.stdout + res.stderr
    msg = res.stderr.strip()
    assert msg.startswith("set-up: error: Python 3.11 is required") and f"{other} is 3." in msg
    assert "apt-get install -y python3.11 python3.11-venv" in msg and "PYTHON=/path/to/python3.11" in msg
    # PYTHON pointing at another version is refused by name
    res = subprocess.run(
        [other, str(BOOTSTRAP), "--check"],
        env={**env, "PYTHON": other},
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert res.returncode == 2 and f"PYTHON={other} is Python 3." in res.stderr, res.stderr


def test_python3_is_not_311_but_python311_is_found(tmp_path):
    other = other_python()
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir()
    (bin_dir / "python3").symlink_to(other)
    (bin_dir / "python3.11").symlink_to("/usr/bin/python3.11")
    res = subprocess.run(
        ["python3", str(BOOTSTRAP), "--check"], env={"PATH": str(bin_dir)}, capture_output=True, text=True,
        timeout=120,
    )  # fmt: skip
    assert res.returncode == 0, res.stdout + res.stderr
    assert f"set-up check: Python 3.11: {bin_dir / 'python3.11'}" in res.stdout


def test_venv_state_follows_the_requirements_stamp(tmp_path):
    (tmp_path / "requirements.txt").write_text("pyyaml\n")
    assert bootstrap.venv_state(tmp_path) == "missing"
    (tmp_path / ".venv" / "bin").mkdir(parents=True)
    (tmp_path / ".venv" / "bin" / "python").symlink_to(sys.executable)
    assert bootstrap.venv_state(tmp_path) == "outdated"  # no stamp: made by an older set-up
    (tmp_path / ".venv" / bootstrap.STAMP).write_text(bootstrap.requirements_hash(tmp_path) + "\n")
    assert bootstrap.venv_state(tmp_path) == "current"
    (tmp_path / "requirements.txt").write_text("pyyaml\ntqdm\n")
    assert bootstrap.venv_state(tmp_path) == "outdated"
    linked = tmp_path / "clone"
    linked.mkdir()
    (linked / ".venv").symlink_to(tmp_path / ".venv")
    assert bootstrap.venv_state(linked) == "linked"  # another checkout's: used as it is, never changed
