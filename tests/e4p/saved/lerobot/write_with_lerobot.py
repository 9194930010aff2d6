"""Writes the LeRobot datasets beside this file with LeRobot's own writer, so the readers are
tested on what LeRobot writes rather than on e4p's idea of it. Not run by the tests (LeRobot
and its dependencies are not e4p's); run by hand in an environment that has it:

    pip install 'lerobot==0.4.4'  # v3.0: python write_with_lerobot.py v3.0
    pip install 'lerobot==0.3.3'  # v2.1: python write_with_lerobot.py v2.1

Three episodes of 20, 25 and 30 frames at 30 fps, a 4-wide action and state, one 8x8 camera
(a video in v3.0, PNG images in v2.1), and two tasks: episodes 0 and 2 "insert the peg",
episode 1 "insert the peg slowly". Values are `expected_action`/`expected_state`, so a test
can check every number read back.
"""

import shutil
import sys
from pathlib import Path

import numpy as np

HERE = Path(__file__).parent
LENGTHS = (20, 25, 30)
TASKS = ("insert the peg", "insert the peg slowly", "insert the peg")


def expected_action(episode: int, frame: int) -> np.ndarray:
    return (episode + frame / 100 + np.arange(4) / 1000).astype(np.float32)


def expected_state(episode: int, frame: int) -> np.ndarray:
    return (-episode - frame / 100 - np.arange(4) / 1000).astype(np.float32)


def main(version: str) -> None:
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    video = version == "v3.0"
    feats = {
        "action": {"dtype": "float32", "shape": (4,), "names": ["x", "y", "z", "gripper"]},
        "observation.state": {"dtype": "float32", "shape": (4,), "names": ["x", "y", "z", "gripper"]},
        "observation.images.wrist": {"dtype": "video" if video else "image", "shape": (8, 8, 3),
                                     "names": ["height", "width", "channels"]},
    }
    root = HERE / f"so101-{version}"
    extra = {"vcodec": "h264"} if video else {}
    ds = LeRobotDataset.create("e4p/so101-insert", fps=30, features=feats, root=root, robot_type="so101",
                               use_videos=video, **extra)
    if video:  # a data file per episode and two files per chunk: the v3.0 layout's chunk/file numbering
        ds.meta.info["data_files_size_in_mb"] = 0.0005
        ds.meta.info["chunks_size"] = 2
    for e, (n, task) in enumerate(zip(LENGTHS, TASKS)):
        for f in range(n):
            frame = {"action": expected_action(e, f), "observation.state": expected_state(e, f),
                     "observation.images.wrist": np.full((8, 8, 3), 10 * e + f, np.uint8)}
            if video:
                ds.add_frame({**frame, "task": task})
            else:
                ds.add_frame(frame, task=task)  # LeRobot 0.3's signature
        ds.save_episode()
    if video:
        ds.finalize()
    # the PNGs LeRobot wrote the frames from (v2.1 also embeds them in the data files; v3.0 leaves
    # the folder empty): e4p reads neither, and they would be most of the fixture
    shutil.rmtree(root / "images", ignore_errors=True)


if __name__ == "__main__":
    main(sys.argv[1])
