"""Helpers for tests that start clic_vacc executables the way `ros2 run` does.

ros2cli is not available (PyPI ROS wheels), so these helpers reproduce what
`ros2 run clic_vacc <exe>` does: ament index lookup of the package prefix,
then <prefix>/lib/clic_vacc/<exe>, which must be an executable file.

Install prefix of clic_vacc (`package_prefix()`): what the ament index
resolves (`get_package_prefix('clic_vacc')` over AMENT_PREFIX_PATH, as
`ros2 run` and a shell that sourced a workspace's install/setup.bash see it),
so the tests run alike from the repository (`make test`: <repo>/install) and
from a standard workspace (ws/src/clic_vacc, `colcon build && colcon test`:
ws/install).  Without an ament entry (a plain `pytest` from an IDE, no
AMENT_PREFIX_PATH; a workspace whose install/setup.bash was not sourced)
it takes the nearest colcon install/ at or above the source tree:
<repo>/install, or <ws>/install for <ws>/src/clic_vacc.
A clic_vacc found in the venv itself (a stray `pip install .`, scripts in
bin/ where `ros2 run` does not look) does not count.

Environment layout (kept in step with the Makefile):
  * AMENT_PREFIX_PATH: the install prefix of clic_vacc first, then the
    venv prefix (where the ROS wheels put share/ament_index).
  * PYTHONPATH: source tree first, then the install site-packages.  Tests and
    the nodes they start import the same (source) code; the install
    site-packages provide the entry-point metadata the executables need.
    `installed_only_env()` drops the source tree, for checks that the
    installed package works on its own.
"""
from __future__ import annotations

import os
import re
import sys
from pathlib import Path

PACKAGE = "clic_vacc"
REPO_ROOT = Path(__file__).resolve().parent.parent
if str(REPO_ROOT) not in sys.path:
    sys.path.insert(0, str(REPO_ROOT))  # before the import below, also under a plain `pytest`

# The domain lock lives in the package: the demo and the benchmarks use it too.
from clic_vacc_nodes.node_processes import DOMAIN_LOCK_DIR, DOMAIN_MAX, DOMAIN_MIN, DomainLease  # noqa: E402,F401

INSTALL_BASE = REPO_ROOT / "install"
PYVER = f"{sys.version_info.major}.{sys.version_info.minor}"


class Ros2RunError(RuntimeError):
    """An executable cannot be resolved the way `ros2 run` would."""


def package_prefix_from_layout(install_base: Path = INSTALL_BASE) -> Path:
    """Prefix colcon installed clic_vacc into (isolated or merged layout)."""
    layout_file = install_base / ".colcon_install_layout"
    layout = layout_file.read_text().strip() if layout_file.is_file() else "isolated"
    return install_base if layout == "merged" else install_base / PACKAGE


def _has_ament_marker(prefix: Path) -> bool:
    return (prefix / "share" / "ament_index" / "resource_index" / "packages" / PACKAGE).is_file()


def package_prefix_from_ament_index(environ=None) -> Path | None:
    """Prefix the ament index (AMENT_PREFIX_PATH of `environ`, default this
    process) resolves clic_vacc to, or None: not on the path, or only the
    venv itself (a `pip install .`, not a colcon install)."""
    env = os.environ if environ is None else environ
    venv = os.path.realpath(sys.prefix)
    for entry in env.get("AMENT_PREFIX_PATH", "").split(os.pathsep):
        # get_package_prefix's search, minus the venv
        if entry and _has_ament_marker(Path(entry)) and os.path.realpath(entry) != venv:
            return Path(entry)
    return None


def package_prefix_from_enclosing_install(source: Path = REPO_ROOT) -> Path | None:
    """Prefix in the nearest colcon install/ at or above the source tree that
    holds clic_vacc: <repo>/install (`make build`), or <ws>/install for a
    source tree at <ws>/src/clic_vacc (`colcon build` in a workspace whose
    install/setup.bash was not sourced)."""
    for base in (source, *source.parents):
        prefix = package_prefix_from_layout(base / "install")
        if _has_ament_marker(prefix):
            return prefix
    return None


def _resolve_package_prefix() -> tuple[Path, str]:
    found = package_prefix_from_ament_index()
    if found:
        return found, "ament index (AMENT_PREFIX_PATH)"
    found = package_prefix_from_enclosing_install()
    if found:
        return found, "colcon install/ enclosing the source tree"
    return package_prefix_from_layout(), "repository layout, not built"


# Resolved once, from the environment pytest started with (conftest then
# puts it first on AMENT_PREFIX_PATH).
PACKAGE_PREFIX, PACKAGE_PREFIX_SOURCE = _resolve_package_prefix()


def package_prefix() -> Path:
    """Install prefix of clic_vacc the tests use (see the module docstring)."""
    return PACKAGE_PREFIX


def install_site_packages(prefix: Path | None = None) -> Path:
    prefix = prefix or package_prefix()
    return prefix / "lib" / f"python{PYVER}" / "site-packages"


def _prepend_unique(value: str | None, *front: str) -> str:
    parts = [p for p in front]
    parts += [p for p in (value or "").split(os.pathsep) if p and p not in parts]
    return os.pathsep.join(parts)


def ament_prefix_path(current: str | None = None) -> str:
    """AMENT_PREFIX_PATH with our install prefix and the venv prefix in front."""
    return _prepend_unique(current, str(package_prefix()), sys.prefix)


def base_env(environ: dict | None = None) -> dict:
    """Environment for project code, independent of ROS_DOMAIN_ID."""
    env = dict(os.environ if environ is None else environ)
    env["AMENT_PREFIX_PATH"] = ament_prefix_path(env.get("AMENT_PREFIX_PATH"))
    env["PYTHONPATH"] = _prepend_unique(
        env.get("PYTHONPATH"), str(REPO_ROOT), str(install_site_packages()))
    env.setdefault("NUMBA_CACHE_DIR", str(REPO_ROOT / ".numba_cache"))
    env["RMW_IMPLEMENTATION"] = "rmw_fastrtps_cpp"
    env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    # Deprecated on Jazzy; any value (even 0) makes rcl print two warnings at
    # every node start, and 1 makes it ignore the discovery range above.
    env.pop("ROS_LOCALHOST_ONLY", None)
    env["MPLBACKEND"] = "Agg"
    # So a test reading a node's stdout sees lines as they are printed.
    env["PYTHONUNBUFFERED"] = "1"
    return env


def installed_only_env(env: dict) -> dict:
    """Copy of env whose PYTHONPATH has the install site-packages but not the
    source tree, like a shell that sourced install/setup.bash."""
    out = dict(env)
    repo = str(REPO_ROOT)
    parts = [p for p in out.get("PYTHONPATH", "").split(os.pathsep)
             if p and os.path.realpath(p) != os.path.realpath(repo)]
    out["PYTHONPATH"] = _prepend_unique(os.pathsep.join(parts), str(install_site_packages()))
    return out


def ros2_run_path(executable: str, package: str = PACKAGE) -> Path:
    """Resolve `ros2 run <package> <executable>` to a path, or raise Ros2RunError.

    Uses the AMENT_PREFIX_PATH of this process (conftest puts the install
    prefix on it).
    """
    from ament_index_python.packages import PackageNotFoundError, get_package_prefix

    try:
        prefix = Path(get_package_prefix(package))
    except PackageNotFoundError as exc:
        raise Ros2RunError(
            f"package {package!r} not found in the ament index; "
            f"AMENT_PREFIX_PATH={os.environ.get('AMENT_PREFIX_PATH', '')!r}. "
            f"Run `make build` (colcon) first, or source the workspace's install/setup.bash.") from exc
    lib_dir = prefix / "lib" / package
    path = lib_dir / executable
    if not path.is_file():
        found = sorted(p.name for p in lib_dir.iterdir()) if lib_dir.is_dir() else []
        raise Ros2RunError(
            f"no executable {executable!r} for package {package!r}: {path} is not a file "
            f"(prefix {prefix}; {lib_dir} has {found or 'nothing'}). "
            f"Is it a console_script in setup.py, and was `make build` run?")
    if not os.access(path, os.X_OK):
        raise Ros2RunError(f"{path} exists but is not executable (mode {oct(path.stat().st_mode)})")
    return path


def shebang_interpreter(path: Path) -> str:
    """Interpreter named on the script's #! line."""
    with open(path, "rb") as fh:
        first = fh.readline().decode(errors="replace").strip()
    if not first.startswith("#!"):
        raise Ros2RunError(f"{path} has no #! line: {first!r}")
    return first[2:].strip().split()[0]


# rclpy (Jazzy) at interpreter exit after SIGINT: the KeyboardInterrupt that its
# handler chains to can land inside Future.__init__ of a Task the executor is
# building; the half-built Task's __del__ then prints this at garbage collection.
# It is rclpy's, after our clean shutdown; any other traceback is ours.
_RCLPY_TASK_DEL = re.compile(
    r"Exception ignored in: <function Future\.__del__ at 0x[0-9a-f]+>\n"
    r"Traceback \(most recent call last\):\n(?:[ \t].*\n)+"
    r"AttributeError: 'Task' object has no attribute '_exception'\n")


def has_traceback(log: str) -> bool:
    """A Python traceback in a node's output, other than rclpy's half-built-Task one."""
    return "Traceback" in _RCLPY_TASK_DEL.sub("", log)
