"""Training clips for the decoders: a few input frames of a sequence and held-out frames
between them.

A clip of sequence ``s`` starting at frame ``a`` with gap ``g`` has ``inputs`` input frames
``a, a + g, ..., a + (inputs - 1) g`` (the frames that are decoded, as the NVS protocol's
sparse inputs) and ``heldout`` held-out frames drawn among the other frames of that window
(the views the decoded Gaussians are also rendered into). The gap ``g`` is drawn per clip in
``min_gap..max_gap`` and the held-out frames likewise, both from ``seed`` and the clip index
(a clip is the same in every epoch and every process).

A sample is only the clip's description (``path``, ``frames`` in time order, ``inputs``,
``heldout``); the task streams the frozen prior over the frames and reads the targets
(:mod:`gush3r.train.decoder_task`), so that every prior (Human3R, an official checkpoint, the
oracle over the sequence's ground truth) sees the frames as it does when streaming.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from gush3r.train.prior_data import ClipSpec, PriorClips

if TYPE_CHECKING:
    from gush3r.body.base import BodyModel

__all__ = ["DecoderClipSpec", "DecoderClips"]


@dataclass(frozen=True)
class DecoderClipSpec:
    """Attributes:
        inputs: decoded frames per clip.
        heldout: held-out frames per clip (0: input views only).
        min_gap, max_gap: frames between consecutive inputs.
        start_every: a clip starts every this many frames of a sequence.
    """

    inputs: int = 2
    heldout: int = 1
    min_gap: int = 2
    max_gap: int = 4
    start_every: int = 2

    def __post_init__(self) -> None:
        if self.inputs < 1 or self.heldout < 0 or self.start_every < 1:
            raise ValueError(f"DecoderClipSpec: need inputs >= 1, heldout >= 0, start_every "
                             f">= 1 (got {self.inputs}, {self.heldout}, {self.start_every})")
        if not 1 <= self.min_gap <= self.max_gap:
            raise ValueError(f"DecoderClipSpec: need 1 <= min_gap ({self.min_gap}) <= "
                             f"max_gap ({self.max_gap})")
        if self.heldout and self.inputs > 1 and self.heldout > (self.inputs - 1) * (
                self.min_gap - 1):
            raise ValueError(f"DecoderClipSpec: {self.heldout} held-out frames do not fit "
                             f"between {self.inputs} inputs {self.min_gap} frames apart")

    @property
    def window(self) -> int:
        """Frames the longest clip spans."""
        return (self.inputs - 1) * self.max_gap + 1 + (self.heldout if self.inputs == 1 else 0)


class DecoderClips(PriorClips):
    """The clips of a folder of ``gush3r synth`` sequences (or of sequences generated on the
    fly into ``cache``; the arguments are :class:`~gush3r.train.prior_data.PriorClips`')."""

    def __init__(self, root: str | Path | None, spec: DecoderClipSpec | None = None, *,
                 generate: int = 0, cache: str | Path | None = None, frames: int = 32,
                 size: tuple[int, int] = (256, 192), people: tuple[int, int] = (1, 3),
                 seed: int = 0, body_model: BodyModel | None = None, need_people: int = 0
                 ) -> None:
        self.clip_spec = spec or DecoderClipSpec()
        base = ClipSpec(length=self.clip_spec.window, max_stride=1,
                        start_every=self.clip_spec.start_every)
        super().__init__(root, base, generate=generate, cache=cache, frames=frames, size=size,
                         people=people, seed=seed, body_model=body_model)
        #: the kept entries of ``index`` (all, or those showing somebody)
        self.clips = (self._clips_with_people(need_people) if need_people
                      else list(range(len(self.index))))

    def _clips_with_people(self, min_pixels: int) -> list[int]:
        """The clips whose first input frame shows somebody (at least ``min_pixels`` mask
        pixels): what the human decoder learns from (the sequences are read now)."""
        seen: dict[tuple[int, int], bool] = {}
        kept = []
        for i, (k, _) in enumerate(self.index):
            seq = self._sequence(k)
            f = self.clip_of(i, len(seq))["inputs"][0]
            if (k, f) not in seen:
                m = seq.read_mask(f)
                counts = np.bincount(m.reshape(-1), minlength=2)[1:]
                seen[(k, f)] = bool((counts >= min_pixels).any())
            if seen[(k, f)]:
                kept.append(i)
        if not kept:
            raise ValueError("no clip shows a person: the human decoder has nothing to learn")
        return kept

    def __len__(self) -> int:
        return len(self.clips)

    def clip_of(self, i: int, num_frames: int) -> dict:
        """Clip ``i``'s frames: ``inputs``, ``heldout`` and all of them in time order."""
        _, start = self.index[i]
        c = self.clip_spec
        rng = np.random.default_rng([self.seed, i, 7])
        if c.inputs == 1:
            window = list(range(start, min(start + c.window, num_frames)))
            inputs = [start]
        else:
            room = (num_frames - 1 - start) // (c.inputs - 1)
            top = max(c.min_gap, min(c.max_gap, room))
            gap = int(rng.integers(c.min_gap, top + 1))
            inputs = [start + k * gap for k in range(c.inputs)]
            window = list(range(start, inputs[-1] + 1))
        others = [f for f in window if f not in inputs]
        n = min(c.heldout, len(others))
        held = sorted(int(f) for f in rng.choice(others, size=n, replace=False)) if n else []
        return {"inputs": inputs, "heldout": held, "frames": sorted(inputs + held)}

    def __getitem__(self, i: int) -> dict:
        if not 0 <= i < len(self):
            raise IndexError(f"clip {i} of {len(self)}")
        j = self.clips[i]
        k, _ = self.index[j]
        seq = self._sequence(k)
        return {"path": str(seq.path), **self.clip_of(j, len(seq))}
