"""Shared fixtures.  See test/ros_helpers.py for the environment layout.

Tests import the physics from the source tree (put first on sys.path here),
and start executables from the colcon install prefix, as `ros2 run` would.
`make test` sets the same environment; setting it again here lets a plain
`.venv/bin/python -m pytest test` work too.
"""
from __future__ import annotations

import os
import sys

import pytest

import ros_helpers
from ros_helpers import REPO_ROOT, DomainLease

# Source tree first: the code under test is the working copy.
if str(REPO_ROOT) not in sys.path[:1]:
    sys.path.insert(0, str(REPO_ROOT))

# In-process ament lookups (ros2_run_path, rclpy message support) and any
# subprocess started without an explicit env see the same layout.
os.environ.pop("ROS_LOCALHOST_ONLY", None)
os.environ.update(ros_helpers.base_env())


def pytest_report_header(config):
    prefix = ros_helpers.package_prefix()
    lines = [f"clic_vacc install prefix: {prefix} (from the {ros_helpers.PACKAGE_PREFIX_SOURCE})"
             + ("" if prefix.is_dir() else "  (MISSING: run `make build`)")]
    stale = _stale_installed_modules()
    if stale:
        lines.append("WARNING: install/ differs from the source tree for "
                     + ", ".join(stale[:8]) + (" ..." if len(stale) > 8 else "")
                     + " -- run `make build`")
    return lines


def _stale_installed_modules() -> list[str]:
    """Source .py files whose installed copy is missing or different."""
    site = ros_helpers.install_site_packages()
    if not site.is_dir():
        return []
    stale = []
    for pkg in ("clic_vacc", "clic_vacc_nodes"):
        for src in sorted((REPO_ROOT / pkg).rglob("*.py")):
            rel = src.relative_to(REPO_ROOT)
            inst = site / rel
            try:
                if not inst.is_file() or inst.read_bytes() != src.read_bytes():
                    stale.append(str(rel))
            except OSError:  # file being written by someone right now
                stale.append(str(rel))
    return stale


@pytest.fixture(scope="session")
def repo_root():
    return REPO_ROOT


@pytest.fixture
def isolated_ros_env(tmp_path, monkeypatch):
    """Env dict for subprocesses, with a ROS_DOMAIN_ID no other test or
    concurrent pytest run holds.  Also sets ROS_DOMAIN_ID in os.environ for
    the test's duration, so an in-process rclpy.init() joins the same domain.
    """
    with DomainLease() as domain_id:
        env = ros_helpers.base_env()
        env["ROS_DOMAIN_ID"] = str(domain_id)
        # Keep ROS logs out of ~/.ros and next to the test's other files.
        env["ROS_LOG_DIR"] = str(tmp_path / "ros_log")
        monkeypatch.setenv("ROS_DOMAIN_ID", str(domain_id))
        monkeypatch.setenv("ROS_LOG_DIR", env["ROS_LOG_DIR"])
        yield env


@pytest.fixture(scope="session")
def isolated_ros_env_session(tmp_path_factory):
    """Like isolated_ros_env, one domain for the whole session (for
    long-lived nodes shared by many tests).  os.environ is left alone."""
    with DomainLease() as domain_id:
        env = ros_helpers.base_env()
        env["ROS_DOMAIN_ID"] = str(domain_id)
        env["ROS_LOG_DIR"] = str(tmp_path_factory.mktemp("ros_log"))
        yield env


@pytest.fixture(scope="session", name="ros2_run_path")
def ros2_run_path_fixture():
    """The ros_helpers.ros2_run_path function: exe name -> Path."""
    return ros_helpers.ros2_run_path


@pytest.fixture(scope="session", name="installed_only_env")
def installed_only_env_fixture():
    """The ros_helpers.installed_only_env function: env -> env without the
    source tree on PYTHONPATH."""
    return ros_helpers.installed_only_env
