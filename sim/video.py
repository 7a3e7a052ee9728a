"""sim_eval.py's videos (--video_dir): one MP4 per episode, agentview | wrist with the instruction and, at the end,
the outcome drawn on it, and a contact sheet of the episodes' last frames per suite.
"""
from pathlib import Path

import numpy as np


class EpisodeVideo:
    """Streams agentview | wrist frames with the instruction (and at the end the outcome) drawn on them to MP4."""
    FPS, BAND = 20, 28

    def __init__(self, path: Path, instruction: str):
        import av
        path.parent.mkdir(parents=True, exist_ok=True)
        self.path, self.instruction, self.container, self.last = path, instruction, av.open(str(path), "w"), None
        self.stream = None

    def frame(self, obs: dict, text: str, color=(255, 255, 255)) -> np.ndarray:
        from PIL import Image, ImageDraw
        a, w = obs["agentview_image"], obs["wrist_image"]
        S = max(256, a.shape[0])  # upscale small renders so the text stays legible
        pair = [Image.fromarray(x).resize((S, S), Image.NEAREST) for x in (a, w)]
        canvas = Image.new("RGB", (2 * S, S + self.BAND), (20, 20, 20))
        canvas.paste(pair[0], (0, self.BAND))
        canvas.paste(pair[1], (S, self.BAND))
        draw = ImageDraw.Draw(canvas)
        draw.text((4, 2), self.instruction[:90], fill=(255, 255, 255))
        draw.text((4, 14), text, fill=color)
        return np.asarray(canvas)

    def add(self, obs: dict, text: str, color=(255, 255, 255), repeat: int = 1):
        import av
        img = self.frame(obs, text, color)
        if self.stream is None:
            self.stream = self.container.add_stream("libx264", rate=self.FPS)
            self.stream.width, self.stream.height, self.stream.pix_fmt = img.shape[1], img.shape[0], "yuv420p"
        for _ in range(repeat):
            for packet in self.stream.encode(av.VideoFrame.from_ndarray(img, format="rgb24")):
                self.container.mux(packet)
        self.last = img

    def close(self, obs: dict | None, success: bool, reason: str, steps: int) -> np.ndarray | None:
        if obs is not None:
            text = f"step {steps}: SUCCESS" if success else f"step {steps}: FAILURE ({reason})"
            self.add(obs, text, (80, 255, 80) if success else (255, 80, 80), repeat=self.FPS)  # hold 1 s
        if self.stream is not None:
            for packet in self.stream.encode():
                self.container.mux(packet)
        self.container.close()
        if self.last is None:
            self.path.unlink(missing_ok=True)
        return self.last


def contact_sheet(thumbs: dict, path: Path, cols: int, width: int = 256):
    """Grid of final frames: one row per task, one column per episode."""
    from PIL import Image
    if not thumbs:
        return
    ims = {k: Image.fromarray(v) for k, v in thumbs.items()}
    h = int(round(width * next(iter(ims.values())).height / next(iter(ims.values())).width))
    rows = sorted({t for t, _ in ims})
    sheet = Image.new("RGB", (cols * width, len(rows) * h), (0, 0, 0))
    for (t, e), im in ims.items():
        sheet.paste(im.resize((width, h), Image.BILINEAR), (e * width, rows.index(t) * h))
    path.parent.mkdir(parents=True, exist_ok=True)
    sheet.save(path)
