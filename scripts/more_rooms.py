"""The `quick` set with more training rooms and the same validation rooms (RESULTS.md, "What DepthNet
can learn at all"): rooms 0-(N-1) at quick's size and frame count, rooms 6 and 7 (quick's validation
rooms, byte for byte the same: a room depends on (seed, index) alone) the validation split.

    python scripts/more_rooms.py N OUT      # then train.py ... --set data.root=OUT
"""
from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))


def main(argv=None) -> int:
    from data import synthetic as S

    n, out = int((argv or sys.argv[1:])[0]), Path((argv or sys.argv[1:])[1])
    q = S.PRESETS["quick"]
    S.PRESETS[f"quick{n}"] = S.Preset(q.height, q.width, n_sequences=n, n_frames=q.n_frames, n_val=q.n_val)
    S.generate(f"quick{n}", 0, out, progress=False)
    names = [f"seq_{i:03d}" for i in range(n)]
    val = {f"seq_{i:03d}" for i in range(q.n_sequences - q.n_val, q.n_sequences)}
    (out / "splits.txt").write_text("".join(f"{s} {'val' if s in val else 'train'}\n" for s in names))
    print(out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
