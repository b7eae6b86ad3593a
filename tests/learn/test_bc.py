import math

import pytest
import torch

from singer.learn.bc import (
    TrainingDivergedError, evaluate_command_loss, evaluate_history_loss, peak_rss_mb, train_command, train_history_net,
)
from singer.learn.data import ParquetSampleStream, read_branch_ids, split_branches
from singer.learn.synthetic import write_synthetic_dataset
from singer.policy.svnet import SVNet, SVNetConfig

SIZE = (24, 18)


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    sp, hp = write_synthetic_dataset(tmp_path_factory.mktemp("bc"), n_branches=10, steps_per_branch=16,
                                     image_size=SIZE, row_group_size=32)
    train, val = split_branches(read_branch_ids([sp]), 0.2, seed=0)

    def factory(ids, shuffle, load_images=True):
        return lambda epoch: ParquetSampleStream([sp], [hp], image_size=SIZE, batch_size=32, shuffle=shuffle, seed=0,
                                                 epoch=epoch, filter_branch_ids=ids, load_images=load_images)
    return factory, train, val


def test_history_net_learns_factors_then_is_frozen(tmp_path):
    sp, hp = write_synthetic_dataset(tmp_path, n_branches=40, steps_per_branch=8, image_size=SIZE, row_group_size=32)
    train, val = split_branches(read_branch_ids([sp]), 0.25, seed=0)

    def factory(ids, shuffle):
        return lambda epoch: ParquetSampleStream([sp], [hp], image_size=SIZE, batch_size=16, shuffle=shuffle, seed=0,
                                                 epoch=epoch, filter_branch_ids=ids, load_images=False)
    torch.manual_seed(0)
    model = SVNet(SVNetConfig(image_size=SIZE))
    before = evaluate_history_loss(model, factory(val, False)(0))
    curves = train_history_net(model, factory(train, True), factory(val, False), epochs=8, lr=3e-3)
    assert [c["phase"] for c in curves] == ["history"] * 8 and [c["epoch"] for c in curves] == list(range(1, 9))
    best = min(c["val_loss"] for c in curves)
    assert best < 0.8 * before
    assert evaluate_history_loss(model, factory(val, False)(0)) == pytest.approx(best)
    assert model.is_frozen("history") and not any(p.requires_grad for p in model.history.parameters())


def test_bc_lowers_validation_loss_keeps_best_and_leaves_history_alone(data):
    factory, train, val = data
    torch.manual_seed(0)
    model = SVNet(SVNetConfig(image_size=SIZE))
    model.freeze_history()
    history_before = {k: v.clone() for k, v in model.history.state_dict().items()}
    before = evaluate_command_loss(model, factory(val, False)(0))
    best, curves = train_command(model, factory(train, True), factory(val, False), epochs=4, lr=1e-3, seed=1)
    vals = [c["val_loss"] for c in curves]
    assert all(math.isfinite(v) for v in vals) and min(vals) < before
    assert evaluate_command_loss(model, factory(val, False)(0)) == pytest.approx(min(vals), rel=1e-5)
    assert all(torch.equal(best[k], v) for k, v in model.state_dict().items())
    assert all(torch.equal(history_before[k], v) for k, v in model.history.state_dict().items())


def test_same_seed_same_curves(data):
    factory, train, val = data
    runs = []
    for _ in range(2):
        torch.manual_seed(5)
        model = SVNet(SVNetConfig(image_size=SIZE, centroid=False))
        _, curves = train_command(model, factory(train, True), factory(val, False), epochs=1, lr=1e-3, seed=7)
        runs.append(curves)
    assert runs[0] == runs[1]


def test_divergence_raises_with_exit_code_2(data):
    factory, train, val = data
    model = SVNet(SVNetConfig(image_size=SIZE))

    def poisoned(epoch):
        for batch in factory(train, False)(epoch):
            batch["target"] = batch["target"] * float("nan")
            yield batch

    with pytest.raises(TrainingDivergedError, match="epoch 1") as info:
        train_command(model, poisoned, factory(val, False), epochs=2)
    assert isinstance(info.value, ValueError) and info.value.exit_code == 2


def test_empty_split_is_named(data):
    factory, train, _ = data
    model = SVNet(SVNetConfig(image_size=SIZE))
    with pytest.raises(ValueError, match="validation"):
        train_history_net(model, factory(train, False, False), factory([10_000], False, False), epochs=1)
    assert peak_rss_mb() > 10


def test_the_arrival_output_learns_its_label_beside_the_command(tmp_path):
    """A policy with an arrival output trains on command MSE + weight * BCE; the curves log
    both parts, and the learned logit separates arrival samples from the rest."""
    from singer.learn.bc import evaluate_arrival_losses, train_command
    from singer.learn.data import ParquetSampleStream
    from singer.learn.synthetic import write_synthetic_dataset
    from singer.policy.svnet import SVNet, SVNetConfig

    samples, heatmaps = write_synthetic_dataset(tmp_path, n_branches=4, steps_per_branch=24, image_size=(32, 24), arrival=True)

    def stream(epoch, shuffle=True):
        return ParquetSampleStream([samples], [heatmaps], image_size=(32, 24), batch_size=32, shuffle=shuffle,
                                   seed=0, epoch=epoch, load_arrival=True)

    torch.manual_seed(0)
    model = SVNet(SVNetConfig(image_size=(32, 24), arrival=True))
    model.freeze_history()
    before = evaluate_arrival_losses(model, stream(0, False))
    _, curves = train_command(model, stream, lambda e: stream(e, False), epochs=60, lr=1e-2, arrival_weight=1.0,
                              freeze_vision=True)
    after = evaluate_arrival_losses(model, stream(0, False))
    assert {"val_command_loss", "val_arrival_loss"} <= set(curves[-1])
    assert after["val_arrival_loss"] < 0.7 * before["val_arrival_loss"]
    assert curves[-1]["val_loss"] == pytest.approx(curves[-1]["val_command_loss"] + curves[-1]["val_arrival_loss"])
    plain = ParquetSampleStream([samples], [heatmaps], image_size=(32, 24), batch_size=32)
    with pytest.raises(ValueError, match="arrival labels"):
        train_command(model, lambda e: plain, lambda e: plain, epochs=1)
