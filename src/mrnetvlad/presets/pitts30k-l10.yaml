# The paper's MR-NetVLAD training (section IV-B): Pittsburgh 30k train, L=10, 640x480,
# conv4+conv5 fine-tuned, K=64, margin 0.1 (plain distance, sqrt(0.1) as the NetVLAD reference),
# SGD lr 1e-4 momentum 0.9 wd 1e-3, x0.5 every 5 epochs, 35 epochs, 4 queries per batch,
# cache refresh every 1000 queries; validation on pitts30k-val, best by R@5; PCA 4096 fitted on
# the training database. Needs $MRNETVLAD_DATA/pittsburgh (see `mrnetvlad evaluate --help`).
model:
  num_clusters: 64
  scales: "1-10"
  resize: [640, 480]
  trainable: conv4+conv5
  weights: auto
dataset: "mat:$MRNETVLAD_DATA/pittsburgh/datasets/pitts30k_train.mat,$MRNETVLAD_DATA/pittsburgh"
val_dataset: pitts30k-val
test_dataset: pitts30k-test
test_variants: [BR, BR+MLR]
test_scales: "1-10"
mining:
  pos_radius: 10
  neg_radius: 25
  num_neg_samples: 1000
  num_negatives: 10
  margin: 0.1
  distance: plain
lr: 0.0001
momentum: 0.9
weight_decay: 0.001
lr_step: 5
lr_gamma: 0.5
epochs: 35
batch_queries: 4
cache_refresh: 1000
patience: 10
recall_ns: [1, 5, 10, 20]
device: cuda
fit_pca: true
pca_dim: 4096
seed: 123
