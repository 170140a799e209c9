"""load_stack: real brackets, every supported format, and every bad input with its message."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

import irradiance
from irradiance import InputError, load_stack


# --------------------------------------------------------------------------- real brackets
def test_memorial_loads_with_its_times_file(data_dir):
    stack = load_stack(data_dir / "memorial")
    # The PNGs are portrait: 512 pixels wide, 768 rows (PIL reports size (512, 768)).
    assert stack.images.shape == (16, 768, 512, 3)
    assert stack.images.dtype == np.uint8 and stack.bit_depth == 8 and not stack.linear
    # shutter_times.txt lists 32 s ... 1/1024 s for memorial0061 ... memorial0076 (by name).
    np.testing.assert_array_equal(stack.times, 2.0 ** np.arange(-10, 6))
    assert Path(stack.paths[0]).name == "memorial0076.png"  # shortest exposure first
    assert Path(stack.paths[-1]).name == "memorial0061.png"
    # Longer shots are brighter: the order of the times file matches the file names. (The
    # shortest shots sit at the noise floor and the longest saturate, so compare groups.)
    means = stack.images.reshape(16, -1).mean(axis=1)
    assert means[-4:].mean() > 3 * means[:4].mean()
    assert np.all(np.diff(means[5:-1]) > 0)


def test_memorial_pixels_match_opencv(data_dir):
    cv2 = pytest.importorskip("cv2")
    stack = load_stack(data_dir / "memorial")
    for i in (0, 15):
        ref = cv2.imread(stack.paths[i], cv2.IMREAD_UNCHANGED)[..., ::-1]
        np.testing.assert_array_equal(stack.images[i], ref)


def test_list_of_files_with_times_argument(data_dir):
    files = sorted((data_dir / "memorial").glob("*.png"))[:3]
    stack = load_stack(files, times=["32", 16, "1/0.125"])
    np.testing.assert_array_equal(stack.times, [8.0, 16.0, 32.0])
    assert [Path(p).name for p in stack.paths] == [f.name for f in files[::-1]]
