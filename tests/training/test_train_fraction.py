"""data.train_fraction: training on a seeded subset of whole trajectories, nested across fractions."""

from __future__ import annotations

import pytest

from come_distill.cache.reader import Cache
from come_distill.training.datamodule import CacheDataModule

from synthetic_cache import make_cache


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    return make_cache(tmp_path_factory.mktemp("fraction") / "c", counts={"train": 32, "val": 4}, shard_bytes=120_000)


def trajectory(key: str) -> str:
    return key.rsplit("/", 1)[0]


def test_subsets_are_whole_trajectories_seeded_and_nested(cache):
    c = Cache(cache)
    assert c.trajectory_subset("train", 1.0) is None
    sizes, previous = [], frozenset()
    for fraction in (1 / 16, 1 / 8, 1 / 4, 1 / 2):
        keys = c.trajectory_subset("train", fraction, seed=3)
        assert previous <= keys and keys == c.trajectory_subset("train", fraction, seed=3)
        sizes.append(len(keys))
        previous = keys
    assert sizes == [2, 4, 8, 16]
    assert c.trajectory_subset("train", 0.25, seed=4) != c.trajectory_subset("train", 0.25, seed=3)
    with pytest.raises(ValueError, match=r"must be in \(0, 1\]"):
        c.trajectory_subset("train", 0.0)


def test_training_reads_only_the_subset_and_all_of_it(cache):
    data = CacheDataModule(str(cache), batch_size=2, num_workers=0, shuffle_buffer=4, train_fraction=0.25, seed=1)
    keep = Cache(cache).trajectory_subset("train", 0.25, seed=1)
    batches = [b["key"] for b, _ in zip(data.train_dataloader(), range(len(keep) // 2))]
    assert {k for b in batches for k in b} == keep  # one epoch of the stream is exactly the subset
    assert {trajectory(k) for k in keep} == {trajectory(k) for b in batches for k in b}
    stream = data.train_dataloader().dataset
    assert len(stream.shards) < len(Cache(cache).shards("train"))  # shards without kept segments are not opened
