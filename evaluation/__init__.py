"""Evaluation of Moving Indoor; ``eval.py`` is the command.

- ``metrics``: the metric functions (NYUv2 depth, flow end-point error, pose error, the filter's
  precision and recall) and the markdown table of a result;
- ``evaluate``: a trained run on its validation split (``evaluate_run``) and a lone checkpoint made
  into a run;
- ``predict``: depth for a folder of images or a video (``eval.py predict``).

Built on ``training``'s runtime, checkpoint, datasets and networks modules; nothing in ``training``
imports this package.
"""
