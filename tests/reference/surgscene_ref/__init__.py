"""PyTorch reference of the surgscene model, written from SPEC.md (§1, §2, §4, §5, §11).

It exists only to produce seeded checkpoints in the authors' formats and golden
inputs/outputs for the Rust tests; nothing here is needed at run time or in CI.
"""
