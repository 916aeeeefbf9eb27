# Larger model for a GPU: DROID-sized encoders and GRU, 4-level radius-3 pyramid, more edges.
net:
  fdim: 128
  hidden: 128
  cdim: 128
  corr_levels: 4
  corr_radius: 3
  adim: 16
  unet_base: 32
  enc_base: 64
train:
  width: 320
  height: 192
  frames: 7
  iters: 15
  edge_radius: 2
  flow_range: [1.0, 4.0]  # target mean flow between consecutive clip frames (grid px at the training size), drawn per clip; frames at most 12 apart (MAX_CLIP_FRAME_STEP), so slow clips may fall short of a high target; synthetic validation keeps 1-4
  lr: 2.5e-4
  steps: 100000
  checkpoint_every: 500
  state_noise: 0.2  # see configs/train_cpu.yaml
  ema_decay: 0.999  # see configs/train_cpu.yaml
  validate_every: 2000  # see configs/train_cpu.yaml
  validate_clips: 48
