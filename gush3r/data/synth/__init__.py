"""Synthetic training data: procedural scenes with Anny people, ray cast with Embree.

``generate_sequences(out_dir, num_sequences, num_frames, width, height, seed, people, split)``
writes ``out_dir/seq_{seed:07d}/`` folders in the :mod:`gush3r.data.sequence` format (RGB,
metric z-depth, instance masks, cameras, Anny parameters with ``model_to_world``); see
:mod:`.generator`. The modules, one job each:

- :mod:`.splits`: train / val / test seed ranges;
- :mod:`.textures`: procedural solid textures; :mod:`.scene`: rooms and open sets;
- :mod:`.appearance`: phenotypes, body parts, clothing; :mod:`.walkcycle`: anny's walk cycle
  file; :mod:`.rig`, :mod:`.gait`: retargeting it with two-bone IK; :mod:`.motion`: paths and
  behaviours; :mod:`.cameras`: camera paths;
- :mod:`.raycast`: Embree ray casting; :mod:`.shading`: Lambert shading; :mod:`.imaging`: one
  frame (colour, depth, ids); :mod:`.generator`: planning, rendering and writing sequences.
"""

from gush3r.data.synth.generator import (
    FPS,
    GENERATOR_VERSION,
    generate_sequence,
    generate_sequences,
    plan_sequence,
    posed_people,
    sequence_name,
)
from gush3r.data.synth.splits import SPLIT_SEEDS, split_of_seed, split_seed

__all__ = [
    "FPS",
    "GENERATOR_VERSION",
    "SPLIT_SEEDS",
    "generate_sequence",
    "generate_sequences",
    "plan_sequence",
    "posed_people",
    "sequence_name",
    "split_of_seed",
    "split_seed",
]
