"""experiments.probe_yaw: its synthetic scenes carry the yaw they are labelled with, its error metric, a run."""
import json

import numpy as np
import pytest

from experiments import probe_yaw


def test_scenes_are_labelled_with_the_object_yaw():
    obs, spec, target, psi = probe_yaw.scenes(np.random.default_rng(0), 64, kp_on_object=4)
    pts = np.asarray(obs.points)
    # object A's 60 cloud points: their principal horizontal axis (numpy PCA) is the labelled yaw
    a = pts[:, :60, :2] - pts[:, :60, :2].mean(1, keepdims=True)
    _, v = np.linalg.eigh(np.einsum("bki,bkj->bij", a, a))
    est = np.arctan2(v[:, 1, -1], v[:, 0, -1])
    assert np.median(probe_yaw.yaw_error_deg(np.stack([np.cos(2 * est), np.sin(2 * est)], -1), psi)) < 3.0
    np.testing.assert_allclose(np.asarray(target), np.stack([np.cos(2 * psi), np.sin(2 * psi)], -1), atol=1e-6)
    # the spec moves A's 4 keypoints (lifted 10 cm by the last step) and keeps B's still; c[0] = u
    c, u = np.asarray(spec.targets), np.asarray(obs.keypoints)
    np.testing.assert_allclose(c[:, 0], u, atol=1e-6)
    np.testing.assert_allclose(c[:, -1, :4, 2] - u[:, :4, 2], 0.1, atol=1e-6)
    np.testing.assert_allclose(c[:, :, 4:], np.broadcast_to(u[:, None, 4:], c[:, :, 4:].shape), atol=1e-6)
    with pytest.raises(ValueError, match="kp_on_object"):
        probe_yaw.scenes(np.random.default_rng(0), 2, kp_on_object=9)


def test_yaw_error_is_an_axis_error_modulo_180():
    psi = np.array([0.1, 0.1, 3.0, 1.0])
    est = np.array([0.1 + np.pi, 0.1 + np.pi / 2, 3.0 - np.pi + 0.2, 1.0 - 0.3])
    pred = np.stack([np.cos(2 * est), np.sin(2 * est)], -1) * 2.5  # the readout's scale does not matter
    np.testing.assert_allclose(probe_yaw.yaw_error_deg(pred, psi), np.degrees([0.0, np.pi / 2, 0.2, 0.3]), atol=1e-6)


def test_probe_runs_and_writes_its_rows(tmp_path):
    out = tmp_path / "probe.json"
    rows = probe_yaw.main(["--steps=2", "--variants=cloud_local", f"--out={out}"])
    assert [r["variant"] for r in rows] == ["cloud_local"] and json.loads(out.read_text()) == rows
    assert 0.0 <= rows[0]["yaw_err_median_deg"] <= 90.0 and rows[0]["kp_on_object"] == 0
    with pytest.raises(SystemExit, match="unknown"):
        probe_yaw.main(["--variants=nope"])
