"""Trajectory discovery for every layout, segments, and splits by trajectory and by env."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from come_distill.sources.datasets import (
    LAYOUTS,
    LayoutError,
    Segment,
    Trajectory,
    cap_segments,
    detect_layout,
    find_trajectories,
    make_segments,
    natural_key,
    split_by_env,
    split_trajectories,
)


def _frames(folder: Path, names: list[str]) -> None:
    """Tiny PNG (or JPEG, by suffix) frames in ``folder``."""
    folder.mkdir(parents=True, exist_ok=True)
    for i, name in enumerate(names):
        Image.fromarray(np.full((4, 6, 3), i, np.uint8)).save(folder / name)


def _v1(root: Path, prefix: str, difficulty: str = "Easy", trajectory: str = "P000", n: int = 3) -> None:
    """One TartanAir v1 trajectory below ``root/prefix``."""
    _frames(root / prefix / difficulty / trajectory / "image_left", [f"{i:06d}_left.png" for i in range(n)])


def _v2(root: Path, env: str, difficulty: str, trajectory: str, camera: str, n: int = 3) -> None:
    """One TartanAir v2 trajectory of one camera."""
    folder = root / env / f"Data_{difficulty}" / trajectory / f"image_{camera}"
    _frames(folder, [f"{i:06d}_{camera}.png" for i in range(n)])


@pytest.mark.parametrize(
    "prefix, env",
    [
        ("abandonedfactory", "abandonedfactory"),
        ("gascola/gascola", "gascola"),
        ("ocean/Data", "ocean"),
        ("mirror/tartanair/hospital", "hospital"),
    ],
)
def test_tartanair_v1_variants(tmp_path, prefix, env):
    _v1(tmp_path, prefix, "Easy", "P000")
    _v1(tmp_path, prefix, "Hard", "P001", n=5)
    assert detect_layout(tmp_path) == "tartanair_v1"
    found = find_trajectories(tmp_path)
    assert [t.key for t in found] == [f"{env}/Easy/P000", f"{env}/Hard/P001"]
    assert [len(t.frames) for t in found] == [3, 5]
    assert found[1].frames[0].name == "000000_left.png"


def test_tartanair_v1_root_is_one_env(tmp_path):
    root = tmp_path / "seasidetown"
    _v1(root, ".", "Easy", "P002")
    assert [t.key for t in find_trajectories(root)] == ["seasidetown/Easy/P002"]


def test_tartanair_v1_other_camera_and_missing_camera(tmp_path):
    _v1(tmp_path, "office")
    _frames(tmp_path / "office/Easy/P000/image_right", ["000000_right.png"])
    assert len(find_trajectories(tmp_path, camera="right")[0].frames) == 1
    with pytest.raises(LayoutError, match="cameras found: left, right"):
        find_trajectories(tmp_path, camera="fisheye")


def test_tartanair_v2_default_and_other_camera(tmp_path):
    _v2(tmp_path, "ArchVizTinyHouseDay", "easy", "P000", "lcam_front")
    _v2(tmp_path, "ArchVizTinyHouseDay", "hard", "P001", "lcam_front", n=2)
    _v2(tmp_path, "ArchVizTinyHouseDay", "easy", "P000", "lcam_left", n=4)
    assert detect_layout(tmp_path) == "tartanair_v2"
    assert [t.key for t in find_trajectories(tmp_path)] == [
        "ArchVizTinyHouseDay/Easy/P000",
        "ArchVizTinyHouseDay/Hard/P001",
    ]
    left = find_trajectories(tmp_path, camera="lcam_left")
    assert [(t.key, len(t.frames)) for t in left] == [("ArchVizTinyHouseDay/Easy/P000", 4)]
    assert left[0].frames[0].name == "000000_lcam_left.png"


def test_tartanair_v2_only_another_camera_is_detected(tmp_path):
    _v2(tmp_path, "Ruins", "easy", "P000", "lcam_right")
    assert detect_layout(tmp_path) == "tartanair_v2"
    with pytest.raises(LayoutError, match="lcam_right"):
        find_trajectories(tmp_path)


def test_both_tartanair_versions_need_a_choice(tmp_path):
    _v1(tmp_path, "office")
    _v2(tmp_path, "Ruins", "easy", "P000", "lcam_front")
    with pytest.raises(LayoutError, match="layout="):
        detect_layout(tmp_path)
    assert [t.key for t in find_trajectories(tmp_path, layout="tartanair_v2")] == ["Ruins/Easy/P000"]


def test_plain_folders(tmp_path):
    _frames(tmp_path / "seqB", ["frame10.png", "frame2.png", "frame1.png"])
    _frames(tmp_path / "city" / "seqA", ["a.jpg", "b.jpeg"])
    _frames(tmp_path / "a" / "b" / "deep", ["0.png"])
    (tmp_path / "seqB" / "notes.txt").write_text("not a frame")
    (tmp_path / "seqB" / ".hidden.png").write_bytes(b"")
    assert detect_layout(tmp_path) == "folders"
    found = find_trajectories(tmp_path)
    assert [t.key for t in found] == ["a__b/-/deep", "city/-/seqA", "folders/-/seqB"]
    assert [p.name for p in found[2].frames] == ["frame1.png", "frame2.png", "frame10.png"]


def test_root_is_one_sequence(tmp_path):
    root = tmp_path / "walk"
    _frames(root, ["1.png", "2.png"])
    assert [t.key for t in find_trajectories(root)] == ["folders/-/walk"]


def test_layout_override_reads_tartanair_as_folders(tmp_path):
    _v1(tmp_path, "office")
    found = find_trajectories(tmp_path, layout="folders")
    assert [t.key for t in found] == ["office__Easy__P000/-/image_left"]
    with pytest.raises(ValueError, match="unknown layout"):
        find_trajectories(tmp_path, layout="kitti")


def test_no_trajectories_lists_the_layouts(tmp_path):
    (tmp_path / "empty" / "Easy" / "P000").mkdir(parents=True)
    (tmp_path / "readme.txt").write_text("nothing here")
    with pytest.raises(LayoutError) as info:
        detect_layout(tmp_path)
    assert isinstance(info.value, ValueError)
    message = str(info.value)
    for layout in LAYOUTS:
        assert layout in message
    assert "image_left/000000_left.png" in message and "Data_easy" in message


def test_missing_root(tmp_path):
    with pytest.raises(FileNotFoundError, match="does not exist"):
        find_trajectories(tmp_path / "nowhere")


def test_result_does_not_depend_on_creation_order(tmp_path):
    for root, order in ((tmp_path / "a", ["x", "y", "z"]), (tmp_path / "b", ["z", "x", "y"])):
        for env in order:
            _v1(root, env)
    keys = [[t.key for t in find_trajectories(tmp_path / r)] for r in ("a", "b")]
    assert keys[0] == keys[1] == ["x/Easy/P000", "y/Easy/P000", "z/Easy/P000"]


def test_natural_key():
    assert sorted(["f10.png", "f2.png", "F1.png"], key=natural_key) == ["F1.png", "f2.png", "f10.png"]


def _trajectory(env: str, name: str, n: int, difficulty: str = "Easy") -> Trajectory:
    """A trajectory of ``n`` made-up frame paths."""
    return Trajectory(env, difficulty, name, tuple(Path(f"/data/{env}/{name}/{i:06d}.png") for i in range(n)))


def test_segment_key_format():
    segment = Segment("ocean", "Hard", "P003", 42, (42, 43), (Path("a"), Path("b")))
    assert segment.key == "ocean/Hard/P003/000042"
    assert segment.trajectory_key == "ocean/Hard/P003"


def test_segments_non_overlapping_and_trailing_frames_dropped():
    segments = make_segments([_trajectory("e", "P000", 10)], length=3)
    assert [s.key for s in segments] == ["e/Easy/P000/000000", "e/Easy/P000/000003", "e/Easy/P000/000006"]
    assert [s.indices for s in segments] == [(0, 1, 2), (3, 4, 5), (6, 7, 8)]
    assert segments[1].frames[0].name == "000003.png"


def test_segments_frame_step_and_stride():
    traj = _trajectory("e", "P000", 13)
    stepped = make_segments([traj], length=3, frame_step=2)
    assert [s.indices for s in stepped] == [(0, 2, 4), (6, 8, 10)]
    overlapping = make_segments([traj], length=4, stride=3)
    assert [s.start for s in overlapping] == [0, 3, 6, 9]
    assert [len(s.frames) for s in make_segments([traj], length=1)] == [1] * 13
    assert make_segments([_trajectory("e", "P001", 2)], length=3) == []


@pytest.mark.parametrize("kwargs", [{"length": 0}, {"length": 2, "frame_step": 0}, {"length": 2, "stride": 0}])
def test_segment_argument_errors(kwargs):
    with pytest.raises(ValueError):
        make_segments([_trajectory("e", "P000", 5)], **kwargs)


def _many(envs: int = 4, per_env: int = 5) -> list[Trajectory]:
    """``envs`` x ``per_env`` trajectories of 4 frames each."""
    return [_trajectory(f"env{e}", f"P{t:03d}", 4) for e in range(envs) for t in range(per_env)]


def test_split_by_trajectory_is_disjoint_deterministic_and_order_free():
    trajectories = _many()
    splits = split_trajectories(trajectories, seed=3)
    assert [len(splits[s]) for s in ("train", "val", "test")] == [16, 2, 2]
    keys = [t.key for split in splits.values() for t in split]
    assert sorted(keys) == sorted(t.key for t in trajectories)  # every trajectory in exactly one split
    assert split_trajectories(list(reversed(trajectories)), seed=3) == splits
    assert split_trajectories(trajectories, seed=4) != splits
    for split in splits.values():
        assert [t.key for t in split] == sorted(t.key for t in split)
    segments = {s: {seg.trajectory_key for seg in make_segments(ts, 2)} for s, ts in splits.items()}
    assert not (segments["train"] & segments["val"]) and not (segments["train"] & segments["test"])


def test_split_small_and_degenerate_fractions():
    three = _many(1, 3)
    assert [len(v) for v in split_trajectories(three).values()] == [1, 1, 1]
    everything = split_trajectories(three, fractions=(1, 0, 0))
    assert [len(v) for v in everything.values()] == [3, 0, 0]
    with pytest.raises(ValueError, match="sum"):
        split_trajectories(three, fractions=(0.5, 0.2, 0.2))


def test_split_by_env():
    trajectories = _many()
    splits = split_by_env(trajectories, {"val": ["env1"], "test": ["env3"]})
    assert {t.env for t in splits["val"]} == {"env1"} and {t.env for t in splits["test"]} == {"env3"}
    assert {t.env for t in splits["train"]} == {"env0", "env2"}
    assert sum(len(v) for v in splits.values()) == len(trajectories)
    with pytest.raises(ValueError, match="envs found: env0, env1, env2, env3"):
        split_by_env(trajectories, {"val": ["nope"]})
    with pytest.raises(ValueError, match="more than one split"):
        split_by_env(trajectories, {"val": ["env1"], "test": ["env1"]})


def test_cap_segments():
    segments = make_segments(_many(2, 3), length=1)  # 24 segments over 6 trajectories
    capped = cap_segments(segments, 5, seed=1)
    assert len(capped) == 5 and set(capped) <= set(segments)
    assert [s.key for s in capped] == sorted(s.key for s in capped)
    assert cap_segments(list(reversed(segments)), 5, seed=1) == capped
    assert len({s.trajectory_key for s in capped}) > 1
    assert cap_segments(segments, None) == segments
    assert cap_segments(segments, 100) == segments
