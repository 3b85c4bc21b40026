"""The wire format the planner server and its client share (traj_vln_mj.planners.wire)."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
from tiny_support import rgb, stage1_request, stage2_request

from traj_vln_mj.planners import wire
from traj_vln_mj.planners.base import ImageConfig


def test_requests_round_trip_through_the_bodies():
    images = ImageConfig(history_count=2, history_size=(32, 32), current_size=(64, 32))
    s1 = stage1_request(images)
    s2 = stage2_request(images, s1)
    body = wire.Stage2Body.model_validate_json(wire.stage2_body(s2).model_dump_json())
    back = wire.stage2_request(body)
    assert back.stage1_answer == s2.stage1_answer and back.stage1.call_index == s1.call_index
    for a, b in [(back.down, s2.down), (back.stage1.current, s1.current)]:
        np.testing.assert_array_equal(a, b)  # PNG is lossless
    assert len(back.stage1.history) == 2 and back.stage1.privileged is None


def test_health_carries_the_image_config():
    images = ImageConfig(history_count=3, patch_multiple=28, history_size=(100, 50))
    health = wire.Health(planner="p", images=images, coord_scale=1000.0)
    again = wire.Health.model_validate_json(health.model_dump_json())
    assert again.images == images and again.coord_scale == 1000.0
    with pytest.raises(ValueError, match="history_count"):
        bad = {"planner": "p", "coord_scale": 1, "images": {"history_count": "x"}}
        wire.Health.model_validate(bad)


def test_bad_images_name_their_field():
    body = wire.stage1_body(stage1_request(ImageConfig(history_count=1)))
    bad = wire.Stage2Body(
        stage1=body.model_copy(update={"current": "%%%"}), stage1_answer="↓", down="x"
    )
    with pytest.raises(wire.BadImageError, match="stage1.current: not valid base64"):
        wire.stage2_request(bad)
    with pytest.raises(ValueError, match="RGB uint8"):
        wire.encode_image(rgb(4, 4).astype(np.float32))


def test_the_client_does_not_import_the_server():
    code = "import sys, traj_vln_mj.planners.remote; print('traj_vln_mj.serve' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"
