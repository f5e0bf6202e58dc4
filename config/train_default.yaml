# gpv-pose train: default configuration (options documented in gpv_pose_core/train_config.py).
# Chosen for training the packaged model in about an hour on a 2-core CPU: fewer points per
# object while training (the network takes any N >= 128), a cached point set, and the paper's
# Ranger optimiser with its flat-then-cosine schedule, but a learning rate of 1e-2 after a
# 20-step warm-up instead of the paper's 1e-4 (tuned for ~150k steps). In 110-step trials
# (batch 8, 128 points, 150 synthetic frames) the loss after 110 steps was 15.0 at 1e-2 and 18.5
# at 3e-3 (26.3 vs 24.4 at 60 steps for 1e-4 vs 1e-3). Override with --set key=value or flags;
# add --time-budget-min to fit the run into a wall-time budget.
split: train
seed: 0
steps: 1500
batch_size: 16
num_points: 256
cache_points: 1028
min_points: 50
use_cache: true
lr: 1.0e-2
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
# Relative share of the batches per category name (unnamed: 1.0), e.g. {mug: 2.0}; {}: in
# proportion to the data.
category_weights: {}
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
