# gpv-pose train: default configuration (options documented in gpv_pose_core/train_config.py).
# Chosen for training the packaged model in about an hour on a 2-core CPU: fewer points per
# object while training (the network takes any N >= 128), a cached point set, a higher learning
# rate than the paper's 1e-4 (which needs ~150k steps) with a short warm-up, and the paper's
# Ranger optimiser with flat-then-cosine schedule. Override with --set key=value or flags.
split: train
seed: 0
steps: 1000
batch_size: 16
num_points: 256
cache_points: 1028
min_points: 50
use_cache: true
lr: 1.0e-3
anneal_point: 0.72
warmup_steps: 20
warmup_factor: 0.01
final_lr_factor: 0.0
betas: [0.95, 0.999]
eps: 1.0e-5
weight_decay: 0.0
lookahead_alpha: 0.5
lookahead_k: 6
gradient_centralization: true
grad_clip_norm: 5.0
device: auto
precision: fp32
threads: 2
num_workers: 0
log_every: 10
checkpoint_every: 100
keep_checkpoints: 3
save_half: true
tensorboard: false
eval_every: 0
eval_split: test
eval_max_frames: 50
augment:
  enabled: true
  scale_prob: 0.3
  scale_range: [0.8, 1.2]
  pose_prob: 0.3
  rotation_max_deg: 15.0
  translation_max_m: 0.05
  cage_prob: 0.3
  cage_range: [0.8, 1.2]
  noise_prob: 0.2
  noise_m: 0.005
loss: {}
