"""The solve's stages, each in its own module; ``core.pipeline.solve_take`` orders them."""
