import cv2
import numpy as np
import pytest
import torch

from rlaif.utils import contact_sheet, write_video, write_png


def test_contact_sheet_layout():
    a = torch.randint(0, 255, (10, 3, 8, 8), dtype=torch.uint8)
    b = torch.randint(0, 255, (4, 3, 8, 8), dtype=torch.uint8)
    sheet = contact_sheet([("a", a), ("b", b)], columns=5, scale=2, label_height=10)
    assert sheet.shape == (2 * (10 + 16), 5 * 16, 3)
    # first tile of row one is frame 0 upscaled
    np.testing.assert_array_equal(sheet[10:26:2, 0:16:2], a[0].permute(1, 2, 0).numpy())


@pytest.mark.parametrize("suffix", [".mp4", ".webm"])
def test_video_and_png_roundtrip(tmp_path, suffix):
    frames = np.zeros((6, 16, 16, 3), dtype=np.uint8)
    frames[:, :, :8] = 200
    path = write_video(tmp_path / f"v{suffix}", frames, fps=5)
    cap = cv2.VideoCapture(str(path))
    count = 0
    ok, first = cap.read()
    while ok:
        count += 1
        ok, _ = cap.read()
    cap.release()
    assert count == 6 and first[:, :8].mean() > 150 and first[:, 8:].mean() < 50
    write_png(tmp_path / "p.png", frames[0])
    assert cv2.imread(str(tmp_path / "p.png")).shape == (16, 16, 3)


def test_bad_frames(tmp_path):
    with pytest.raises(ValueError, match="uint8"):
        write_video(tmp_path / "x.mp4", np.zeros((2, 8, 8, 3), dtype=np.float32))
    with pytest.raises(ValueError, match="suffix"):
        write_video(tmp_path / "x.avi", np.zeros((2, 8, 8, 3), dtype=np.uint8))
    with pytest.raises(ValueError, match="channels"):
        contact_sheet([("x", np.zeros((2, 5, 8, 8), dtype=np.uint8))])
