"""movingindoor.data: datasets, generators and tools for the training and evaluation data.

Modules (import the one you need; this package imports nothing heavy itself):

* ``data.synthetic``  -- the embedded synthetic indoor video set: procedural rooms ray-cast with
  Warp, handheld trajectories with pure-rotation segments, ground-truth flow (``gt_flow``), the
  reader ``load_sequence``, and the command line ``python -m data.synthetic``. The on-disk format
  is described in ``data/README.md``. Its parts: ``data.synthetic_scene`` (rooms), ``data.synthetic_camera``
  (intrinsics, trajectories), ``data.synthetic_render`` (the Warp ray-caster), ``data.synthetic_reader``
  (reading a set, ``gt_flow``); ``data.synthetic`` re-exports their names.
* ``data.sequences``  -- the base of every video loader (items, resizing, held-out frames, unreadable
  frames) and the loader of the synthetic format; its helpers sit one floor down in ``data.resampling``,
  ``data.calibration`` and ``data.splits`` (re-exported from ``data.sequences``).
* ``data.nyu``        -- NYU Depth V2 raw sequences.
* ``data.tum``        -- TUM RGB-D sequences.
* ``data.sevenscenes`` -- 7-Scenes, and 3DMatch / SUN3D sequences in the same layout.
* ``data.video``      -- a user's own video: a plain folder of frames or a video file, no poses.
* ``data.export_frames`` -- ``python -m data.export_frames``: any loader's sequence as such a folder.
* ``data.registry``   -- ``build_dataset(kind, root, ...)``, one name per on-disk format.
* ``data.seeds``      -- sparse flow seeds from feature matching: the front (and ``python -m data.seeds``)
  of ``data.seed_settings``, ``data.feature_matching``, ``data.match_filters``, ``data.seed_cache`` and
  ``data.seed_eval``, whose names it re-exports.
* ``data.flow_gt``    -- flow ground truth from depth and an EPnP or known pose.
* ``data.visualize``  -- ``flow_to_rgb``, ``depth_to_rgb``, ``image_grid``, ``save_grid``, ``ContactSheet``.
* ``data.progress``   -- ``progress``, a minimal tqdm-like progress bar on stderr.
"""
