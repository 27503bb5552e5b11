# Nordland 64x32 small-scale training ablation: L=3 (scales 1,2,4) with a scale-specific
# vocabulary of {34, 18, 12} centres (supplementary table "common_distrib_vocab"; compare with
# nordland64-ablation at scales "1,2,4", the shared vocabulary of 64).
# Train frames 0-2399 (every 12th), validation 2206-2399 (every 24th, for best-by-R@5),
# test 2400-3575 (every 12th); winter queries vs summer database, frame index = position.
model:
  num_clusters: 64
  scales: "1,2,4"
  scale_clusters: [34, 18, 12]
  resize: [320, 160]
  trainable: conv5
  weights: auto
dataset: nordland64
frames: [0, 2400, 12]
val_dataset: nordland64
val_frames: [2206, 2400, 24]
test_dataset: nordland64
test_frames: [2400, 3576, 12]
test_variants: [BR, BR+MLR]
test_scales: "1,2,4"
mining:
  pos_radius: 1
  neg_radius: 10
  num_neg_samples: 1000
  num_negatives: 10
  margin: 0.1
cluster:
  max_descriptors: 50000
  max_images: 200
  niter: 100
lr: 0.001
epochs: 2
queries_per_epoch: 64
batch_queries: 4
cache_refresh: 1000
recall_ns: [1, 5, 10]
cache_frozen_prefix: true
bootstrap: 1000
seed: 123
