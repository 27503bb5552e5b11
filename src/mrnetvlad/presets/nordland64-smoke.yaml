# Smoke test of the whole chain (train -> fit-pca -> evaluate) on real Nordland 64x32 frames,
# in well under 3 minutes on 2 CPU cores. Data: $MRNETVLAD_DATA/nordland64/{summer,winter}.
# Positions are frame indices: positives within 1 frame, negatives beyond 10 frames.
model:
  num_clusters: 16
  scales: "1,2,4"
  resize: [128, 64]
  trainable: conv5
  weights: auto
dataset: nordland64
frames: [0, 2400, 60]
val_dataset: nordland64
val_frames: [2210, 2400, 30]
test_dataset: nordland64
test_frames: [2400, 3576, 60]
test_variants: [BR, BR+MLR]
test_scales: "1,2,4"
mining:
  pos_radius: 1
  neg_radius: 10
  num_neg_samples: 1000
  num_negatives: 10
  margin: 0.1
cluster:
  max_descriptors: 5000
  max_images: 40
  niter: 20
lr: 0.001
epochs: 2
queries_per_epoch: 12
batch_queries: 4
cache_refresh: 1000
recall_ns: [1, 5, 10]
cache_frozen_prefix: true
fit_pca: true
pca_dim: 32
pca_variants: [BR, BR+MLR]
bootstrap: 200
seed: 123
