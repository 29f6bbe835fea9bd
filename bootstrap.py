#!/usr/bin/env python3
"""The set-up of this checkout: Python 3.11, the headless-rendering libraries, and ``.venv`` from requirements.txt.

Standard library only, so that any Python 3 runs it. ``./setup.sh`` runs it; ``python run_system.py`` and
``./test.sh`` run it themselves when ``.venv`` is missing or out of date (requirements.txt changed since the venv
was made: the SHA-256 of requirements.txt is stamped into ``.venv``). One progress line per step. When something
the set-up cannot do itself is missing, it stops with exit status 2 and the exact command to run.

``python3 bootstrap.py --check`` only checks the interpreter and the libraries (it changes nothing).
A ``.venv`` that is a symbolic link belongs to another checkout: it is used as it is and never changed.
"""

from __future__ import annotations

import ctypes
import glob
import hashlib
import os
import shutil
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parent
PY_VERSION = (3, 11)
"""The interpreter the ROS 2 Jazzy wheels on PyPI are built for."""
STAMP = ".rm_requirements.sha256"
"""File in .venv: the SHA-256 of the requirements.txt it was made from."""
STEPS = 5

EGL_LIBRARIES = ("libEGL.so.1", "libGL.so.1", "libEGL_mesa.so.0", "swrast_dri.so")
"""What MUJOCO_GL=egl needs on a machine without a GPU driver: the EGL and GL dispatchers (glvnd), Mesa's EGL
vendor library and its software rasteriser (a DRI driver, found in the DRI driver folders)."""
EGL_PACKAGES = ("libegl1", "libgl1", "libegl-mesa0", "libgl1-mesa-dri")
OSMESA_LIBRARIES = ("libOSMesa.so.8|libOSMesa.so.6",)
OSMESA_PACKAGES = ("libosmesa6",)
DRI_FOLDERS = (
    "/usr/lib/x86_64-linux-gnu/dri",
    "/usr/lib/aarch64-linux-gnu/dri",
    "/usr/lib64/dri",
    "/usr/lib/dri",
)
IMPORT_CHECK = (
    "import warnings; warnings.simplefilter('ignore'); "
    "import rclpy, torch, mujoco, gymnasium, cv2, mcap; from rm_policy import cpu_kernels; "
    "print('set-up ok: torch', torch.__version__, 'mujoco', mujoco.__version__, "
    "'(rclpy, gymnasium, cv2, mcap import); CPU kernels', 'built' if cpu_kernels.library() else "
    "'NOT built: no working C compiler, so the relational blocks run about 1.5x slower (apt-get install gcc)')"
)
"""Imports every dependency and builds the C kernels of rm_policy.cpu_kernels into the cache (under a second)."""


class SetupError(Exception):
    """Something the set-up cannot do itself: the text says what is missing and the exact command."""


def say(step: int, text: str) -> None:
    print(f"set-up [{step}/{STEPS}] {text}", flush=True)


def _is_root() -> bool:
    return hasattr(os, "geteuid") and os.geteuid() == 0


def _sudo() -> str:
    return "" if _is_root() else "sudo "


# ------------------------------------------------------------------------------------------------ interpreter
def python_version(exe: str) -> tuple[int, int] | None:
    """(major, minor) of the interpreter ``exe``, or None if it does not run."""
    try:
        out = subprocess.run(
            [exe, "-c", "import sys; print(*sys.version_info[:2])"],
            capture_output=True,
            text=True,
            timeout=60,
        )
    except OSError:
        return None
    parts = out.stdout.split()
    return (int(parts[0]), int(parts[1])) if out.returncode == 0 and len(parts) == 2 else None


def find_python(environ: dict[str, str] | None = None) -> str:
    """The Python 3.11 to make .venv with: $PYTHON, else python3.11 on PATH, else this interpreter or python3 if
    either is 3.11. SetupError with the command to install it otherwise."""
    environ = dict(os.environ if environ is None else environ)
    path = environ.get("PATH", "")
    want = ".".join(map(str, PY_VERSION))
    chosen = environ.get("PYTHON")
    if chosen:
        exe = shutil.which(chosen, path=path) or chosen
        version = python_version(exe)
        if version != PY_VERSION:
            got = "does not run" if version is None else f"is Python {version[0]}.{version[1]}"
            raise SetupError(
                f"PYTHON={chosen} {got}; expected Python {want} (the ROS 2 Jazzy wheels are built for it): set "
                f"PYTHON=/path/to/python{want}, or unset it to use python{want} from PATH"
            )
        return exe
    seen = []
    for exe in (shutil.which(f"python{want}", path=path), sys.executable, shutil.which("python3", path=path)):
        if not exe or any(s.startswith(f"{exe} ") for s in seen):
            continue
        version = python_version(exe)
        if version == PY_VERSION:
            return exe
        seen.append(f"{exe} is {'not runnable' if version is None else '{}.{}'.format(*version)}")
    raise SetupError(
        f"Python {want} is required (the ROS 2 Jazzy wheels on PyPI are built for it) and none was found (no "
        f"python{want} on PATH; {'; '.join(seen) or 'no python3 either'}). On Debian 12 / Ubuntu 22.04 install it "
        f"with: {_sudo()}apt-get install -y python{want} python{want}-venv (Ubuntu 24.04: first "
        f"{_sudo()}add-apt-repository -y ppa:deadsnakes/ppa); elsewhere install Python {want} and set "
        f"PYTHON=/path/to/python{want}"
    )


# ------------------------------------------------------------------------------------------------ libraries
def _loads(name: str) -> bool:
    """True when the shared library ``name`` loads (a DRI driver is looked up in the DRI driver folders)."""
    candidates = [name]
    if name.endswith("_dri.so"):
        folders = [*os.environ.get("LIBGL_DRIVERS_PATH", "").split(":"), *DRI_FOLDERS]
        candidates = [p for f in folders if f for p in glob.glob(os.path.join(f, name))]
    for candidate in candidates:
        try:
            ctypes.CDLL(candidate)
            return True
        except OSError:
            continue
    return False


def missing_libraries(backend: str) -> list[str]:
    """The libraries of headless-rendering ``backend`` ('egl' or 'osmesa') that do not load here."""
    names = EGL_LIBRARIES if backend == "egl" else OSMESA_LIBRARIES
    return [name for name in names if not any(_loads(alt) for alt in name.split("|"))]


def library_fix(backend: str, missing: list[str], is_root: bool, has_apt: bool) -> tuple[str, str]:
    """What to do about ``missing`` libraries: ('install', apt-get command) when running as root with apt-get,
    else ('stop', the message with the exact command)."""
    packages = " ".join(EGL_PACKAGES if backend == "egl" else OSMESA_PACKAGES)
    what = "EGL + Mesa" if backend == "egl" else "OSMesa"
    lacking = (
        f"headless rendering (MUJOCO_GL={backend}) needs {what}, and {', '.join(missing)} cannot be loaded"
    )
    if has_apt and is_root:
        return "install", f"apt-get install -y {packages}"
    if has_apt:
        return "stop", f"{lacking}: install them with: sudo apt-get install -y {packages}"
    other = "OSMesa (libOSMesa) and MUJOCO_GL=osmesa" if backend == "egl" else "EGL + Mesa and MUJOCO_GL=egl"
    return "stop", (
        f"{lacking}, and this system has no apt-get: install the packages that provide them (on Debian/Ubuntu: "
        f"{packages}) with its package manager, or {other}"
    )


def check_libraries(step: int, *, install: bool) -> None:
    """Load the rendering libraries; install them with apt-get when root (``install``), else SetupError."""
    backend = os.environ.get("MUJOCO_GL", "egl").lower()
    if backend not in ("egl", "osmesa"):
        raise SetupError(
            f"MUJOCO_GL={backend!r} is not a headless backend; expected egl or osmesa (or unset it)"
        )
    missing = missing_libraries(backend)
    names = ", ".join(EGL_LIBRARIES if backend == "egl" else ("libOSMesa",))
    if not missing:
        say(step, f"headless rendering (MUJOCO_GL={backend}): {names} load")
        return
    action, text = library_fix(backend, missing, _is_root(), shutil.which("apt-get") is not None)
    if action == "stop" or not install:
        if action == "install":  # --check changes nothing: say what the set-up would run
            text = f"headless rendering (MUJOCO_GL={backend}) needs {', '.join(missing)}: install them with: {text}"
        raise SetupError(text)
    say(step, f"headless rendering (MUJOCO_GL={backend}): {', '.join(missing)} missing; installing (running as "
        f"root): apt-get update && {text}")  # fmt: skip
    env = {**os.environ, "DEBIAN_FRONTEND": "noninteractive"}
    for cmd in (["apt-get", "update", "-qq"], text.split()):
        if subprocess.run(cmd, env=env).returncode != 0:
            raise SetupError(f"`{' '.join(cmd)}` failed (see above); run it yourself, then run this again")
    still = missing_libraries(backend)
    if still:
        raise SetupError(
            f"{', '.join(still)} still cannot be loaded after `{text}`; see the apt-get output above"
        )


# ------------------------------------------------------------------------------------------------ the venv
def requirements_hash(repo: Path = REPO) -> str:
    return hashlib.sha256((repo / "requirements.txt").read_bytes()).hexdigest()


def venv_state(repo: Path = REPO) -> str:
    """'linked' (a symbolic link: made elsewhere, used as it is), 'missing', 'outdated' (requirements.txt changed
    since it was made, or no stamp) or 'current'."""
    venv = repo / ".venv"
    if venv.is_symlink():
        return "linked"
    if not (venv / "bin" / "python").exists():
        return "missing"
    stamp = venv / STAMP
    if not stamp.is_file() or stamp.read_text().strip() != requirements_hash(repo):
        return "outdated"
    return "current"


def setup(repo: Path = REPO, *, quiet_if_current: bool = False) -> None:
    """Every step, each with its progress line; nothing to do when .venv is current (or a link)."""
    state = venv_state(repo)
    venv = repo / ".venv"
    if state in ("current", "linked"):
        if not quiet_if_current:
            what = (
                f"a link to {os.path.realpath(venv)}: used as it is, never changed here"
                if state == "linked"
                else "up to date (requirements.txt unchanged since it was made)"
            )
            print(f"set-up: .venv is {what}; nothing to do", flush=True)
        return
    reason = "missing" if state == "missing" else "out of date (requirements.txt changed since it was made)"
    print(
        f"set-up: .venv is {reason}: setting it up ({STEPS} steps; a few minutes the first time)", flush=True
    )
    python = find_python()
    version = python_version(python)
    say(1, f"Python {version[0]}.{version[1]}: {python}")
    check_libraries(2, install=True)
    vpy = venv / "bin" / "python"
    if state == "missing":
        say(3, f"virtual environment: {python} -m venv .venv")
        made = subprocess.run([python, "-m", "venv", str(venv)], capture_output=True, text=True)
        if made.returncode != 0:
            want = ".".join(map(str, PY_VERSION))
            raise SetupError(
                f"`{python} -m venv .venv` failed ({made.stderr.strip().splitlines()[-1:] or made.returncode}); on "
                f"Debian/Ubuntu the venv module is a package of its own: {_sudo()}apt-get install -y "
                f"python{want}-venv, then run this again"
            )
        _run([str(vpy), "-m", "pip", "install", "--quiet", "--upgrade", "pip"])
    else:
        say(3, "virtual environment: .venv exists; updating it")
    say(4, "pip install -r requirements.txt (ROS 2 Jazzy wheels, PyTorch CPU, MuJoCo, gymnasium, test tools, the "
        "four workspace packages)")  # fmt: skip
    (venv / STAMP).unlink(missing_ok=True)
    _run([str(vpy), "-m", "pip", "install", "--quiet", "-r", str(repo / "requirements.txt")], cwd=repo)
    check = subprocess.run([str(vpy), "-c", IMPORT_CHECK], capture_output=True, text=True, cwd=repo)
    if check.returncode != 0:
        raise SetupError(f"the installed packages do not import: {check.stderr.strip()[-800:]}")
    (venv / STAMP).write_text(requirements_hash(repo) + "\n")
    say(5, f"{check.stdout.strip()}; .venv stamped")


def _run(cmd: list[str], cwd: Path | None = None) -> None:
    """Run a step's command; its output is shown only when it fails (one progress line per step otherwise)."""
    res = subprocess.run(cmd, cwd=cwd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    if res.returncode != 0:
        print("\n".join(res.stdout.splitlines()[-40:]), file=sys.stderr)
        raise SetupError(
            f"`{' '.join(cmd)}` failed (its output is above); fix the cause and run ./setup.sh again"
        )


def check() -> None:
    """``--check``: the interpreter and the libraries only; changes nothing."""
    python = find_python()
    version = python_version(python)
    print(f"set-up check: Python {version[0]}.{version[1]}: {python}", flush=True)
    check_libraries(2, install=False)


def main(argv: list[str] | None = None) -> int:
    args = sys.argv[1:] if argv is None else argv
    if args not in ([], ["--check"]):
        print("usage: bootstrap.py [--check]", file=sys.stderr)
        return 2
    try:
        check() if args else setup()
    except SetupError as exc:
        print(f"set-up: error: {exc}", file=sys.stderr, flush=True)
        return 2
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
