"""augment.py: the flip, the photometric jitter (stage 1) and the random shift (stage 2)."""
import numpy as np
import torch

from xsvla import augment


def test_hflip():
    img = np.arange(2 * 3).reshape(2, 3, 1).repeat(3, 2).astype(np.uint8)
    np.testing.assert_array_equal(augment.hflip(img)[:, 0], img[:, 2])
    t = torch.from_numpy(img).permute(2, 0, 1)
    assert torch.equal(augment.hflip(t), torch.from_numpy(augment.hflip(img)).permute(2, 0, 1))
    np.testing.assert_array_equal(augment.hflip(augment.hflip(img)), img)


def test_photometric_jitter_changes_colours_not_geometry():
    img = np.full((64, 64, 3), 120, np.uint8)
    img[10:30, 40:56] = (220, 30, 30)  # a red box right of center
    rng = np.random.default_rng(0)
    for _ in range(5):
        out = augment.photometric_jitter(img, rng)
        assert out.shape == img.shape and out.dtype == np.uint8
        assert np.abs(out.astype(int) - img).mean() > 0.5
        diff = np.abs(out.astype(int) - out[0, 0]).sum(-1) > 40  # pixels unlike the background
        ys, xs = np.nonzero(diff)
        assert abs(ys.mean() - 19.5) < 0.5 and abs(xs.mean() - 47.5) < 0.5
        assert ys.min() >= 9 and ys.max() <= 30 and xs.min() >= 39 and xs.max() <= 56


def test_random_shift_moves_each_image_within_pad_and_repeats_under_a_seed():
    S, pad = 16, 3
    imgs = torch.zeros(4, 2, 3, S, S)
    imgs[..., 7, 7] = 1.0  # one bright pixel per image, 7 px from every edge (> pad: never clipped)
    assert augment.random_shift(imgs, 0) is imgs
    torch.manual_seed(0)
    out = augment.random_shift(imgs, pad)
    assert out.shape == imgs.shape
    where = [torch.nonzero(o[0]).tolist() for o in out.reshape(8, 3, S, S)]
    assert all(len(w) == 1 for w in where)  # moved, not smeared or lost
    shifts = {(y - 7, x - 7) for ((y, x),) in where}
    assert all(abs(dy) <= pad and abs(dx) <= pad for dy, dx in shifts) and len(shifts) > 1  # each draws its own
    torch.manual_seed(0)
    assert torch.equal(augment.random_shift(imgs, pad), out)
    edge = torch.arange(S, dtype=torch.float32).expand(1, 1, 3, S, S)  # a ramp along x: shifted, edges repeated
    row = augment.random_shift(edge, pad)[0, 0, 0, 0]
    assert any(torch.equal(row, (torch.arange(S) + d).clamp(0, S - 1).float()) for d in range(-pad, pad + 1))
