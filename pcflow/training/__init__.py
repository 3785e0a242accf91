"""``pcflow train``: the resumable, distributed world-model training job, and the run-folder layout.

``trainer`` (``TrainConfig``, ``train``) and
``checkpoints`` (where a run keeps its checkpoints,
``load_checkpoint_model``, which every job that reads a trained model uses).
"""
