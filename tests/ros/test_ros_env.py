"""The ROS test fixtures isolate each test (domain id, discovery range, log directory)."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

_seen: list[int] = []


@pytest.mark.ros
@pytest.mark.parametrize("i", range(3))
def test_ros_env_is_isolated(ros_env, ros_domain_allocator, tmp_path, i):
    assert ros_domain_allocator.min_id <= ros_env.domain_id <= ros_domain_allocator.max_id
    assert ros_env.domain_id not in _seen, "domain id reused within the run"
    _seen.append(ros_env.domain_id)
    assert os.environ["ROS_DOMAIN_ID"] == str(ros_env.domain_id) == ros_env.env["ROS_DOMAIN_ID"]
    assert ros_env.env["ROS_AUTOMATIC_DISCOVERY_RANGE"] == "LOCALHOST"
    assert ros_env.env["RMW_IMPLEMENTATION"] == "rmw_fastrtps_cpp"
    assert Path(ros_env.env["ROS_LOG_DIR"]) == ros_env.log_dir
    assert ros_env.log_dir.is_relative_to(tmp_path)
    assert Path(ros_env.env["AMENT_PREFIX_PATH"]).joinpath("share", "microgrid_interfaces").is_dir()


@pytest.mark.ros
def test_domain_ids_are_exclusive(ros_env, ros_domain_allocator):
    held = [ros_domain_allocator.acquire() for _ in range(10)]
    try:
        assert len(set(held)) == len(held)
        assert ros_env.domain_id not in held
    finally:
        for d in held:
            ros_domain_allocator.release(d)
