# Default model and training for 2 CPU cores (about a second or two per step).
net:
  fdim: 64
  hidden: 64
  cdim: 64
  corr_levels: 3
  corr_radius: 3
  adim: 8
  unet_base: 16
  enc_base: 32
train:
  width: 160
  height: 96
  frames: 7
  iters: 15
  edge_radius: 2  # DROID's training graph; radius 1 leaves a weak chain (pose error 3x larger for the same flow noise)
  flow_range: [1.0, 4.0]  # target mean flow between consecutive clip frames (grid px at the training size), drawn per clip; frames at most 12 apart (MAX_CLIP_FRAME_STEP), so slow clips may fall short of a high target; synthetic validation keeps 1-4
  lr: 1.0e-4  # batch of one clip: a lower rate than DROID's 2.5e-4 (batch 4); 2.5e-4 diverged here
  steps: 20000
  checkpoint_every: 25
  state_noise: 0.2  # stages 1-2: random kicks to the solver state at 20 % of the iterations, against the GRU anchoring on its own state (frontend/train/state_noise.py)
  ema_decay: 0.999  # weight average over ~1000 steps, used for evaluation and the next stage (frontend/train/weight_average.py)
  validate_every: 250  # 48 validation clips (about a minute) every 250 steps; best.pt keeps the best (frontend/train/validation.py)
  validate_clips: 48
  autocast: auto  # the network's layers in bfloat16 where the hardware has native bf16 (1.5x faster steps measured on a Zen 4 CPU), else float32; the DBA mirror always float32
  losses:
    # the paper's four terms (pose 10, flow 0.05, repro 0.01, metric 0.01) plus a RAFT-style term on the
    # targets themselves: with the paper's terms alone the flow learned slowly at CPU budgets (a few
    # thousand steps), see checkpoints/README.md
    target_flow: 1.0
