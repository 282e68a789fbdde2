"""The default model's training data: g1-moves with captions and a human_ref proxy per clip.

    python experiments/default_model/build_dataset.py WORK      # -> WORK/dataset

The same dataset as ``experiments/pico_finetune.py`` builds (one function,
``build_data``): every g1-moves clip at 30 FPS, its two captions, and 22
human-reference joints placed on the G1 itself (``g1_proxy_human_joints``;
g1-moves has no paired human motion), split by clip (10 % held out).
"""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from pico_finetune import build_data  # noqa: E402

if __name__ == "__main__":
    if len(sys.argv) != 2:
        raise SystemExit(__doc__)
    print(build_data(Path(sys.argv[1])))
