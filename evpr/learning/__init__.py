"""The torch side: the two-branch network (``model``), its training (``training``) and the
evaluation of trained checkpoints (``evaluation``).

Nothing on the serving side (``evpr.runtime``, ``evpr.client``, ``index_builder``,
``service``) imports it; ``model_export`` turns its checkpoints into the ONNX files those read.
"""
