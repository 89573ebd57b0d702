"""movingindoor.data: datasets, generators and tools for the training and evaluation data.

Modules (import the one you need; this package imports nothing heavy itself):

* ``data.synthetic``  -- the embedded synthetic indoor video set: procedural rooms ray-cast with
  Warp, handheld trajectories with pure-rotation segments, ground-truth flow (``gt_flow``), the
  reader ``load_sequence``, and the command line ``python -m data.synthetic``. The on-disk format
  is described in ``data/README.md``.
* ``data.sequences``  -- the base of every video loader (items, resizing, held-out frames, unreadable
  frames) and the loader of the synthetic format.
* ``data.nyu``        -- NYU Depth V2 raw sequences.
* ``data.tum``        -- TUM RGB-D sequences.
* ``data.sevenscenes`` -- 7-Scenes, and 3DMatch / SUN3D sequences in the same layout.
* ``data.video``      -- a user's own video: a plain folder of frames or a video file, no poses.
* ``data.export_frames`` -- ``python -m data.export_frames``: any loader's sequence as such a folder.
* ``data.registry``   -- ``build_dataset(kind, root, ...)``, one name per on-disk format.
* ``data.seeds``      -- sparse flow seeds from feature matching.
* ``data.visualize``  -- ``flow_to_rgb``, ``depth_to_rgb``, ``image_grid``, ``save_grid``, ``ContactSheet``.
* ``data.progress``   -- ``progress``, a minimal tqdm-like progress bar on stderr.
"""
