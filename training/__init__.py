"""The three training stages of Moving Indoor and what they stand on; ``train.py`` is the command.

=================  ==========================================================================
module             holds
=================  ==========================================================================
runtime            :class:`Runtime`: device and process-group facts (one process or a torchrun rank)
checkpoint         atomic writes, the checkpoint loader and its architecture check
run_folder         the run folder: resolved config, ``meta.json``, ``metrics.jsonl``, logging set-up
datasets           the configured dataset, its cached sparse seeds, batches to the device
networks           the models built from the config and what they compute on a batch (flows, poses)
caches             stage 3's caches of the frozen teacher's flows and the poses they imply
loop               :class:`Stage` (optimizer, checkpoint, resumable loop), the loader and batch order
stages             stage 1 (SF-Net) and stage 3 (DepthNet + PoseNet), their pictures
rotation_filter    stage 2: the pure-rotation filter and ``filter.json``
=================  ==========================================================================

``evaluation/`` builds on ``runtime``, ``checkpoint``, ``datasets`` and ``networks``; nothing here
imports ``evaluation``, ``train`` or ``eval``.
"""
