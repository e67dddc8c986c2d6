"""Figures: written atomically as valid PNGs whose content follows the data."""

from __future__ import annotations

import numpy as np
import pytest
from matplotlib import image as mpimg

from nbpe import se3
from nbpe.occupancy import GridSpec
from nbpe.report import plot_belief_cloud, plot_occupancy

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def _read_png(path) -> np.ndarray:
    """Decode with matplotlib's PNG reader (Pillow): ``[H, W, 3 or 4]`` floats in [0, 1]."""
    assert path.read_bytes()[:8] == PNG_MAGIC
    return mpimg.imread(path)[..., :3]


def _coloured(img: np.ndarray) -> int:
    """Pixels with a clear hue (not white, grey or black): max - min channel > 0.25."""
    return int(np.sum(img.max(axis=-1) - img.min(axis=-1) > 0.25))


def _model(n=200, seed=0):
    """A small cylinder wall with a handle-like bump, object frame, metres."""
    rng = np.random.default_rng(seed)
    a = rng.uniform(0, 2 * np.pi, n)
    z = rng.uniform(0, 0.1, n)
    pts = np.c_[0.04 * np.cos(a), 0.04 * np.sin(a), z]
    pts[: n // 10, 0] += 0.02  # the "handle"
    return pts


def _cloud(n=400, seed=1):
    rng = np.random.default_rng(seed)
    table = np.c_[rng.uniform(-0.2, 0.2, (n, 2)), np.zeros(n)]
    return table


def _poses(k=6, seed=2):
    ang = np.linspace(-1.0, 1.0, k)
    quat = np.stack([np.cos(ang / 2), 0 * ang, 0 * ang, np.sin(ang / 2)], -1)
    pos = np.random.default_rng(seed).normal(0, 0.003, (k, 3))
    return np.concatenate([pos, quat], -1)


def test_belief_cloud_png_is_written_and_shows_the_hypotheses(tmp_path):
    out = tmp_path / "new" / "dir" / "belief.png"  # parent folders are created
    poses = _poses()
    got = plot_belief_cloud(out, _cloud(), _model(), poses, np.linspace(0.1, 1.0, 6),
                            true_pose=se3.identity_pose(), title="mug")
    assert got == out and out.is_file()
    assert [p.name for p in out.parent.iterdir()] == ["belief.png"]  # no temp file left
    img = _read_png(out)
    assert img.shape[0] > 300 and img.shape[1] > 600
    assert img.std() > 0.05 and _coloured(img) > 500
    # With the hypotheses far apart, the top view spreads the colours over more pixels.
    spread = poses.copy()
    spread[:, 0] = np.linspace(-0.15, 0.15, 6)
    img2 = _read_png(plot_belief_cloud(tmp_path / "spread.png", _cloud(), _model(), spread,
                                       None))
    assert _coloured(img2) > _coloured(img)


def test_belief_cloud_without_cloud_and_capped_poses(tmp_path):
    out = plot_belief_cloud(tmp_path / "b.png", np.zeros((0, 3)), _model(50), _poses(30),
                            np.ones(30), max_poses=5)
    assert _coloured(_read_png(out)) > 100


@pytest.mark.parametrize("kwargs, match", [
    (dict(path="belief.jpg"), "png"),
    (dict(cloud_points=np.zeros((5, 2))), "cloud_points"),
    (dict(cloud_points=np.full((5, 3), np.nan)), "cloud_points"),
    (dict(model_points=np.zeros((0, 3))), "model_points"),
    (dict(poses=np.zeros((3, 6))), "poses"),
    (dict(weights=np.ones(4)), "weights"),
    (dict(weights=-np.ones(3)), "weights"),
    (dict(weights=np.zeros(3)), "weights"),
    (dict(true_pose=np.zeros(3)), "true_pose"),
])
def test_belief_cloud_bad_input(tmp_path, kwargs, match):
    args = dict(path="b.png", cloud_points=_cloud(10), model_points=_model(10),
                poses=_poses(3), weights=None)
    args.update(kwargs)
    path = tmp_path / args.pop("path")
    with pytest.raises(ValueError, match=match):
        plot_belief_cloud(path, args.pop("cloud_points"), args.pop("model_points"),
                          args.pop("poses"), args.pop("weights"), **args)
    assert not any(tmp_path.iterdir())  # nothing half-written


SPEC = GridSpec(lower=(-0.1, -0.1, 0.0), cell=0.01, shape=(20, 20, 10))


def _block(p):
    """A grid with a 6 x 6 x 4 block of cells at probability ``p``, zero elsewhere."""
    prob = np.zeros(SPEC.shape)
    prob[7:13, 7:13, 2:6] = p
    return prob.reshape(-1)


def test_occupancy_png_opacity_follows_probability(tmp_path):
    imgs = [_read_png(plot_occupancy(tmp_path / f"{p}.png", SPEC, _block(p), title=str(p)))
            for p in (0.95, 0.5, 0.2, 0.02)]
    # Same cells, only p differs: a likelier block is more opaque (and darker), so it moves
    # the image farther from the white background; below min_prob nothing is drawn at all.
    ink = [float(np.sum(1.0 - img)) for img in imgs]
    assert ink[0] > ink[1] > ink[2] > ink[3]
    img_hi = imgs[0]
    assert _coloured(img_hi) > 1000
    assert img_hi.shape[0] > 300 and img_hi.shape[1] > 600


def test_occupancy_caps_cells(tmp_path):
    prob = np.random.default_rng(0).uniform(0.0, 1.0, SPEC.num_cells)
    out = plot_occupancy(tmp_path / "cap.png", SPEC, prob, min_prob=0.5, max_cells=300)
    assert _coloured(_read_png(out)) > 100


@pytest.mark.parametrize("kwargs, match", [
    (dict(path="o.svg"), "png"),
    (dict(prob=np.zeros(7)), "prob"),
    (dict(prob=np.full(SPEC.num_cells, 1.5)), "prob"),
    (dict(prob=np.full(SPEC.num_cells, np.nan)), "prob"),
    (dict(min_prob=1.0), "min_prob"),
    (dict(spec=(1, 2, 3)), "spec"),
])
def test_occupancy_bad_input(tmp_path, kwargs, match):
    args = dict(path="o.png", spec=SPEC, prob=np.zeros(SPEC.num_cells))
    args.update(kwargs)
    with pytest.raises(ValueError, match=match):
        plot_occupancy(tmp_path / args.pop("path"), args.pop("spec"), args.pop("prob"),
                       **args)
    assert not any(tmp_path.iterdir())


def _red(img: np.ndarray) -> int:
    """Pixels that are clearly red (the stopped hand's spheres and the stop marker)."""
    r, g, b = img[..., 0], img[..., 1], img[..., 2]
    return int(np.sum((r > 0.6) & (g < 0.45) & (b < 0.45)))


def test_action_figure_draws_the_hand_spheres(tmp_path):
    from nbpe.report import plot_action

    t_n, s = 6, 5
    wrist = np.zeros((t_n, 7))
    wrist[:, 0] = np.linspace(-0.15, 0.0, t_n)
    wrist[:, 2] = 0.08
    wrist[:, 3] = 1.0
    centres = wrist[:, None, :3] + np.linspace(0, 0.04, s)[None, :, None] * [0, 0, -1]
    radii = np.full(s, 0.01)
    pose = _poses(1)[0]
    base = plot_action(tmp_path / "plain.png", _cloud(), _model(), pose, wrist, 3)
    hand = plot_action(tmp_path / "hand.png", _cloud(), _model(), pose, wrist, 3,
                       hand_path=centres, sphere_radii=radii,
                       hypotheses=[(pose, 0.7, 4), (_poses(3)[2], 0.2, t_n)])
    assert _red(_read_png(hand)) > _red(_read_png(base)) + 50
    assert _coloured(_read_png(hand)) > _coloured(_read_png(base))
    with pytest.raises(ValueError, match="hand_path"):
        plot_action(tmp_path / "bad.png", _cloud(), _model(), pose, wrist, 3,
                    hand_path=centres[:-1], sphere_radii=radii)
