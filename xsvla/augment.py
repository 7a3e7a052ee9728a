"""Image augmentations of both training stages: what csd.py and lfm.py do to a frame beyond reading it.

Stage 1 (Method §Stage 1, App. A.1): horizontal flip (csd.py mirrors the label and the instruction with it) and
photometric jitter, with no other geometric augmentation; the jitter ranges are lerobot's ImageTransforms
defaults (the paper names none). Stage 2: none by default, as in SmolVLA (the paper names none);
DrQ's random shift is a study (`python -m analysis.train_studies --random_shift N`).
"""
import numpy as np
import torch
from PIL import Image, ImageEnhance


def hflip(img):
    """Horizontal mirror: numpy (..., H, W, C) or torch (..., C, H, W)."""
    if torch.is_tensor(img):
        return img.flip(-1)
    if isinstance(img, Image.Image):
        return img.transpose(Image.Transpose.FLIP_LEFT_RIGHT)
    return np.ascontiguousarray(np.asarray(img)[..., :, ::-1, :])


JITTER = {"brightness": (0.8, 1.2), "contrast": (0.8, 1.2), "saturation": (0.5, 1.5),
          "hue": (-0.05, 0.05), "sharpness": (0.5, 1.5)}  # lerobot ImageTransforms defaults


def photometric_jitter(img, rng: np.random.Generator):
    """Brightness, contrast, saturation, hue, sharpness in random amounts; never moves a pixel.

    img: uint8 (H, W, 3) numpy or a PIL image; returns the same kind."""
    pil = img if isinstance(img, Image.Image) else Image.fromarray(np.asarray(img, np.uint8))
    f = {k: rng.uniform(*r) for k, r in JITTER.items()}
    pil = ImageEnhance.Brightness(pil).enhance(f["brightness"])
    pil = ImageEnhance.Contrast(pil).enhance(f["contrast"])
    pil = ImageEnhance.Color(pil).enhance(f["saturation"])
    h, s, v = pil.convert("HSV").split()
    h = h.point(lambda p: (p + int(round(f["hue"] * 255))) % 256)
    pil = Image.merge("HSV", (h, s, v)).convert("RGB")
    pil = ImageEnhance.Sharpness(pil).enhance(f["sharpness"])
    return pil if isinstance(img, Image.Image) else np.asarray(pil)


def random_shift(images: torch.Tensor, pad: int) -> torch.Tensor:
    """Each image moved by a random whole-pixel offset in [-pad, pad] on each axis, edges repeated (stage 2, opt-in).

    images: (B, n_cam, C, S, S) float; every image of every camera draws its own offset from torch's global RNG
    (lfm.py seeds it per step, so a resumed run draws the same). The paper is silent on stage-2 augmentation and
    SmolVLA uses none (pad 0, the default, returns the input); this is DrQ's random shift (Kostrikov et al., 2020:
    pad 4 px of 84, replicate, crop back), offered as a study of generalisation to new layouts."""
    if pad <= 0:
        return images
    B, N, C, S, _ = images.shape
    padded = torch.nn.functional.pad(images.reshape(B * N, C, S, S), (pad,) * 4, mode="replicate")
    off = torch.randint(0, 2 * pad + 1, (B * N, 2)).tolist()
    return torch.stack([x[:, y:y + S, x0:x0 + S] for x, (y, x0) in zip(padded, off)]).reshape(B, N, C, S, S)
