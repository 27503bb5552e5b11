"""The performance suite: ``python -m benchmarks [--quick] [--only P1,P3] [--json FILE]``.

Run from the repository root. Every target is a *ratio measured side by side in one run*, so it
holds on a noisy shared machine (see :mod:`benchmarks.timing`); ``docs/performance.md`` says
what each figure means, ``benchmarks/README.md`` how to run it. One module per target:

=====  ================================  ==========================================================
id     module                            measure (target)
=====  ================================  ==========================================================
P1     :mod:`benchmarks.p1_aggregation`  MR-NetVLAD aggregation vs the per-centre loop of
                                         ``mrnetvlad.models.reference`` (>= 20x) and vs the one-bmm
                                         floor (<= 1.5x); peak tensor memory (<= the loop's);
                                         max abs diff of the descriptors (<= 1e-5)
P2     :mod:`benchmarks.p2_multires`     BR+MLR (L=10) / BR extraction time, real images (<= 1.65)
P3     :mod:`benchmarks.p3_extract`      end-to-end ``extract`` / bare encoder throughput (>= 0.85)
P4     :mod:`benchmarks.p4_memory`       peak RSS evaluating 100k x 4096 float32, 10k queries
                                         (<= 2.5 GB)
P5     :mod:`benchmarks.p5_index`        ``ivfpq-refine`` vs exact search, real BR+PCA descriptors
                                         + 200k distractors: queries/s (>= 20x), R@1 loss (<= 1 pt)
P6     :mod:`benchmarks.p6_cache`        feature-cache refresh / bare multi-res extraction (<= 1.1)
=====  ================================  ==========================================================

Importing this package imports nothing else: P4's child process (``python -m
benchmarks.p4_memory``) measures its own memory and must not carry the other targets' imports.
"""
