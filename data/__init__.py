"""movingindoor.data: datasets, generators and tools for the training and evaluation data.

Modules (import the one you need; this package imports nothing heavy itself):

* ``data.synthetic``  -- the embedded synthetic indoor video set: procedural rooms ray-cast with
  Warp, handheld trajectories with pure-rotation segments, ground-truth flow (``gt_flow``), the
  reader ``load_sequence``, and the command line ``python -m data.synthetic``. The on-disk format
  is described in ``data/README.md``.
* ``data.sequences``  -- torch Dataset classes over sequence folders in that format.
* ``data.nyu``        -- NYU Depth V2 raw sequences.
* ``data.tum``        -- TUM RGB-D sequences.
* ``data.seeds``      -- sparse flow seeds from feature matching.
* ``data.visualize``  -- ``flow_to_rgb``, ``depth_to_rgb``, ``image_grid``, ``save_grid``.
* ``data.progress``   -- ``progress``, a minimal tqdm-like progress bar on stderr.
"""
