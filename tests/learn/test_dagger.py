import numpy as np
import pytest
import torch

from singer.learn.bc import FrozenVisionCache, evaluate_command_loss
from singer.learn.dagger import beta_schedule, choose_best_round, expert_executes, retrain_command_head
from singer.learn.data import ParquetSampleStream, read_branch_ids, split_branches
from singer.learn.synthetic import write_synthetic_dataset
from singer.policy.svnet import SVNet, SVNetConfig

SIZE = (24, 18)


def _round(r, success, collision):
    return {"round": r, "val_success": success, "val_collision": collision}


def test_rollback_picks_best_success_then_fewer_collisions_then_earlier():
    series = [_round(0, 0.40, 0.30), _round(1, 0.55, 0.20), _round(2, 0.70, 0.25), _round(3, 0.70, 0.10),
              _round(4, 0.70, 0.10), _round(5, 0.50, 0.05)]
    assert choose_best_round(series) == 3
    assert choose_best_round(list(reversed(series))) == 3  # order of the list does not matter
    assert choose_best_round([_round(0, 0.8, 0.1), _round(1, 0.6, 0.0), _round(2, 0.8, 0.2)]) == 0  # BC kept
    with pytest.raises(ValueError, match="round 0"):
        choose_best_round([_round(1, 0.5, 0.1)])
    with pytest.raises(ValueError, match="finite"):
        choose_best_round([_round(0, float("nan"), 0.1)])


def test_beta_schedule():
    assert beta_schedule() == 0.0 and beta_schedule("off", 5) == 0.0
    assert beta_schedule("exponential", 1) == 1.0 and beta_schedule("exponential", 3, decay=0.5) == 0.25
    assert beta_schedule("linear", 1, num_rounds=4) == 1.0 and beta_schedule("linear", 5, num_rounds=4) == 0.0
    assert beta_schedule("constant", 7, beta0=0.3) == 0.3
    with pytest.raises(ValueError, match="schedule"):
        beta_schedule("cosine", 1)
    coins = [expert_executes(0.3, 0, 1, e, s) for e in range(20) for s in range(50)]
    assert coins == [expert_executes(0.3, 0, 1, e, s) for e in range(20) for s in range(50)]
    assert 0.2 < np.mean(coins) < 0.4 and not any(expert_executes(0.0, 0, 1, 0, s) for s in range(50))


def test_retrain_freezes_vision_and_history_byte_identical(tmp_path):
    sp, hp = write_synthetic_dataset(tmp_path, n_branches=6, steps_per_branch=12, image_size=SIZE, row_group_size=32)
    train, val = split_branches(read_branch_ids([sp]), 0.34, seed=0)

    def factory(ids, shuffle):
        return lambda epoch: ParquetSampleStream([sp], [hp], image_size=SIZE, batch_size=16, shuffle=shuffle, seed=0,
                                                 epoch=epoch, filter_branch_ids=ids, load_images=epoch == 1)
    torch.manual_seed(0)
    model = SVNet(SVNetConfig(image_size=SIZE))
    before = {k: v.clone() for k, v in model.state_dict().items()}
    _, curves = retrain_command_head(model, factory(train, True), factory(val, False), epochs=3, lr=1e-3)
    assert [c["phase"] for c in curves] == ["dagger"] * 3
    after = model.state_dict()
    for k in before:
        if k.startswith(("vision.", "history.")):
            assert before[k].numpy().tobytes() == after[k].numpy().tobytes(), k
    assert any(not torch.equal(before[k], after[k]) for k in before if k.startswith("command."))
    assert model.is_frozen("vision") and model.is_frozen("history")
    # the feature cache changes nothing but the cost
    cache = FrozenVisionCache(model)
    with_cache = evaluate_command_loss(model, factory(val, False)(1), cache)
    assert len(cache) == 12 * len(val)
    assert with_cache == pytest.approx(evaluate_command_loss(model, factory(val, False)(1)), rel=1e-6)


def test_stored_vision_features_serve_a_retrain_without_images(tmp_path):
    from singer.learn.bc import vision_features
    from singer.learn.dagger import read_vision_features, write_vision_features

    sp, hp = write_synthetic_dataset(tmp_path, n_branches=6, steps_per_branch=12, image_size=SIZE, row_group_size=32)
    train, val = split_branches(read_branch_ids([sp]), 0.34, seed=0)
    torch.manual_seed(0)
    model = SVNet(SVNetConfig(image_size=SIZE))
    fixed = lambda: ParquetSampleStream([sp], [hp], image_size=SIZE, batch_size=16)  # noqa: E731
    ids, feats = vision_features(model, fixed())
    assert ids.shape == (72,) and feats.shape == (72, model.config.vision_hidden[-1]) and feats.dtype == np.float32
    again_ids, again = vision_features(model, fixed())
    assert np.array_equal(ids, again_ids) and again.tobytes() == feats.tobytes()  # a pure function of weights + data
    write_vision_features(tmp_path / "features.parquet", ids, feats)
    back_ids, back = read_vision_features(tmp_path / "features.parquet")
    assert np.array_equal(back_ids, ids) and back.tobytes() == feats.tobytes()

    def factory(split, shuffle, images):
        return lambda epoch: ParquetSampleStream([sp], [hp], image_size=SIZE, batch_size=16, shuffle=shuffle, seed=0,
                                                 epoch=epoch, filter_branch_ids=split, load_images=images)
    model.freeze_vision()
    cache = FrozenVisionCache(model)
    cache.preload(back_ids, back)
    before = {k: v.clone() for k, v in model.state_dict().items()}
    _, curves = retrain_command_head(model, factory(train, True, False), factory(val, False, False), epochs=3,
                                     lr=1e-3, vision_cache=cache)
    assert curves[-1]["val_loss"] < curves[0]["val_loss"] * 1.5 and all(np.isfinite(c["val_loss"]) for c in curves)
    assert any(not torch.equal(before[k], v) for k, v in model.state_dict().items() if k.startswith("command."))
    # A sample the stored features do not cover needs its image: a clear error, not a silent zero.
    partial = FrozenVisionCache(model)
    partial.preload(back_ids[:10], back[:10])
    with pytest.raises(ValueError, match="images"):
        retrain_command_head(model, factory(train, True, False), factory(val, False, False), epochs=1,
                             vision_cache=partial)
    other = SVNet(SVNetConfig(image_size=SIZE))
    other.freeze_vision()
    with pytest.raises(ValueError, match="another model"):
        retrain_command_head(model, factory(train, True, False), factory(val, False, False), epochs=1,
                             vision_cache=FrozenVisionCache(other))


def _reference(n=40):
    """A straight reference along +x at 1 m/s, 20 Hz, level attitude."""
    from singer.sim import frames

    t = np.arange(n) / 20.0
    x = np.stack([frames.hover_state([0.05 * k, 0.0, 1.2]) for k in range(n)])
    return t, x


def test_the_deviation_filter_keeps_off_reference_and_near_goal_states_until_goal_entry():
    from singer.learn.dagger import annotation_mask
    from singer.sim import frames

    ref_t, ref_x = _reference()
    states = ref_x.copy()
    states[5, 1] = 0.31                                   # 0.31 m off the reference: kept
    states[6, 1] = 0.29                                   # within 0.3 m: dropped
    states[7, 6:10] = frames.yaw_to_quat(np.radians(16))  # 16 deg off: kept
    states[8, 6:10] = frames.yaw_to_quat(np.radians(14))  # 14 deg: dropped
    far_goal = np.array([100.0, 0.0, 1.2])
    keep = annotation_mask(ref_t, states, ref_t, ref_x, far_goal, 2.0, rule="deviation")
    assert np.flatnonzero(keep).tolist() == [5, 7]
    assert annotation_mask(ref_t, states, ref_t, ref_x, far_goal, 2.0, rule="all").all()
    # A goal 6 m down the line: states within 5 m kept (from x = 1 m), none from the first entry
    # within 4.2 m (x = 1.8 m) on.
    goal = np.array([6.0, 0.0, 1.2])
    keep = annotation_mask(ref_t, states, ref_t, ref_x, goal, 4.2, rule="deviation")
    to_goal = np.linalg.norm(states[:, :3] - goal, axis=1)
    entry = int(np.flatnonzero(to_goal <= 4.2)[0])
    assert 20 < entry < len(ref_t) - 1 and keep[20:entry].all() and not keep[entry:].any()
    assert keep[:entry].tolist() == [bool(d <= 5.0) or k in (5, 7) for k, d in enumerate(to_goal[:entry])]
    # Times past the reference's end compare with its last state.
    late = annotation_mask(ref_t[-1] + np.arange(3) / 20.0, np.repeat(ref_x[-1:], 3, axis=0), ref_t, ref_x, far_goal,
                           2.0, rule="deviation")
    assert not late.any()
    with pytest.raises(ValueError, match="annotation rule"):
        annotation_mask(ref_t, states, ref_t, ref_x, goal, 1.9, rule="some")
