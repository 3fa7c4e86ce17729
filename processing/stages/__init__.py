"""The pipeline's stages, one module each: ``run(ctx: StageContext) -> Path``, resumable.

Their order and weights are in ``processing.pipeline`` (``STAGES``), the one list of stages.
"""
