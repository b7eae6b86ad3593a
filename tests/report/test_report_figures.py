import cv2
import numpy as np
import pytest
from report_testdata import SPEC, make_episodes

from singer.report import figures as F
from singer.report import tables as T

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
EXTENT = (0.0, 8.0, 0.0, 5.0)
TARGETS = {"green clock": (4.0, 3.0, 1.0), "cardboard boxes": (6.0, 1.0)}


def occupancy():
    occ = np.zeros((50, 80), dtype=bool)
    occ[20:30, 30:40] = True
    return occ


def heat_example(k):
    yy, xx = np.mgrid[0:36, 0:64]
    heat = np.exp(-((xx - 45) ** 2 + (yy - 10) ** 2) / 40.0)
    rgb = np.zeros((36, 64, 3), dtype=np.uint8)
    rgb[..., 1] = (xx * 4).astype(np.uint8)
    return {"rgb": rgb, "heatmap": (heat * 255).astype(np.uint8) if k == 0 else heat,
            "centroid": (2 * 45.5 / 64 - 1, 2 * 10.5 / 36 - 1, 0.05), "title": f"example {k}"}


def render_all(out, episodes, rounds, curves):
    failed = F.sample_episodes(episodes, outcomes=["collision", "out_of_sight", "timeout"], per_outcome=1)
    frames = [np.full((36, 64, 3), 40 * i, dtype=np.uint8) for i in range(len(failed))]
    frames[0] = None
    return [
        F.plot_outcome_breakdown(out / "outcomes.png", T.outcome_breakdown(episodes)),
        F.plot_dagger_curve(out / "dagger_curve.png", rounds, baselines={"centroid": 0.7}),
        F.plot_bc_losses(out / "bc_loss.png", curves),
        F.plot_topdown_trajectories(out / "trajectories.png", occupancy=occupancy(), extent=EXTENT,
                                    episodes=F.sample_episodes(episodes, per_outcome=3), targets=TARGETS),
        F.plot_failure_examples(out / "failures.png", occupancy=occupancy(), extent=EXTENT,
                                episodes=failed, targets=TARGETS, final_frames=frames),
        F.plot_heatmap_examples(out / "heatmaps.png", [heat_example(0), heat_example(1)]),
    ]


def test_figures_are_valid_and_byte_identical(tmp_path, episodes, rounds, curves):
    first = render_all(tmp_path / "a", episodes, rounds, curves)
    second = render_all(tmp_path / "b", episodes, rounds, curves)
    for a, b in zip(first, second, strict=True):
        data = a.read_bytes()
        assert data.startswith(PNG_SIGNATURE), a.name
        image = cv2.imread(str(a), cv2.IMREAD_COLOR)
        assert image is not None and image.shape[0] > 100 and image.shape[1] > 100, a.name
        assert image.std() > 5, a.name  # something was drawn
        assert b"Software" not in data and b"matplotlib" not in data.lower(), a.name
        assert data == b.read_bytes(), a.name


def test_outcome_breakdown_figure_depends_on_data(tmp_path, episodes):
    a = F.plot_outcome_breakdown(tmp_path / "a.png", T.outcome_breakdown(episodes))
    other = make_episodes([r for r in SPEC if r[0] != "bc@plain"])
    b = F.plot_outcome_breakdown(tmp_path / "b.png", T.outcome_breakdown(other))
    assert a.read_bytes() != b.read_bytes()
    with pytest.raises(ValueError, match="at least one variant"):
        F.plot_outcome_breakdown(tmp_path / "c.png", [])


def test_standard_figures(tmp_path, episodes, rounds, curves):
    written = F.standard_figures(tmp_path, breakdown=T.outcome_breakdown(episodes), rounds=rounds,
                                 curves=curves)
    assert written == {"outcomes": "outcomes.png", "dagger_curve": "dagger_curve.png",
                       "bc_loss": "bc_loss.png"}
    assert all((tmp_path / p).read_bytes().startswith(PNG_SIGNATURE) for p in written.values())
    assert F.standard_figures(tmp_path / "none", breakdown=T.outcome_breakdown([]), rounds=None,
                              curves=[]) == {}


def test_sample_episodes_is_deterministic_and_limited(episodes):
    picked = F.sample_episodes(episodes, policy="bc@plain", regime="seen", per_outcome=1)
    assert sorted(e["outcome"] for e in picked) == ["collision", "out_of_sight", "success", "timeout"]
    assert picked == F.sample_episodes(episodes.to_pylist(), policy="bc@plain", regime="seen",
                                       per_outcome=1)
    assert F.trajectory_xyz(picked[0]).shape == (6, 3)
    assert F.sample_episodes(episodes, policy="nobody") == []


def test_centroid_pixel_inverts_the_feature_convention():
    x, y, r = F.centroid_pixel((2 * 45.5 / 64 - 1, 2 * 10.5 / 36 - 1, 0.0), 64, 36)
    assert (x, y, r) == pytest.approx((45.0, 10.0, 0.0))
    _, _, r = F.centroid_pixel((0.0, 0.0, 1.0), 64, 36)
    assert np.pi * r * r == pytest.approx(64 * 36)


def test_bad_figure_inputs(tmp_path, episodes):
    with pytest.raises(ValueError, match="multiple of 3"):
        F.trajectory_xyz({"traj_pos_m": [1.0, 2.0]})
    with pytest.raises(ValueError, match=r"\(H, W\)"):
        F.plot_topdown_trajectories(tmp_path / "x.png", occupancy=np.zeros(5), extent=EXTENT, episodes=[])
    with pytest.raises(ValueError, match="extent"):
        F.plot_topdown_trajectories(tmp_path / "x.png", occupancy=occupancy(), extent=(1, 0, 0, 1),
                                    episodes=[])
    bad = heat_example(0)
    bad["heatmap"] = bad["heatmap"][:10]
    with pytest.raises(ValueError, match="does not match"):
        F.plot_heatmap_examples(tmp_path / "x.png", [bad])
    failed = F.sample_episodes(episodes, outcomes=["collision"], per_outcome=1)
    with pytest.raises(ValueError, match="final_frames"):
        F.plot_failure_examples(tmp_path / "x.png", occupancy=occupancy(), extent=EXTENT, episodes=failed,
                                final_frames=[None, None])


def test_topdown_view_holds_every_target_and_track():
    from singer.report.figures import view_limits

    ext = (0.0, 8.0, 0.0, 5.5)
    # The green clock hangs on the wall at y = 5.96, outside the flyable extent; a track ends next to it.
    targets = {"green clock": (3.0, 5.96, 1.5), "boxes": (7.0, 1.0, 0.3)}
    track = np.array([[1.0, 1.0], [2.9, 5.8], [np.nan, np.nan]])
    x0, x1, y0, y1 = view_limits(ext, targets, [track])
    assert (x0, x1, y0) == (0.0, 8.0, 0.0) and y1 >= 5.96 + 0.2
    assert view_limits(ext, {}, []) == ext  # nothing outside: the extent itself
    x0, _, _, _ = view_limits(ext, {}, [np.array([[-1.0, 2.0]])])
    assert x0 <= -1.0 - 0.2
