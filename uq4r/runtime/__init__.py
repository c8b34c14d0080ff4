"""runtime: how a built model runs: the input rules of ``encode`` / ``Predictor.predict`` (``inputs``),
the fp32 / bf16 inference regions (``precision``) and the CPU allocator settings (``malloc``)."""
