# `dgacrl record-human out=DIR episodes=N`: the simulated human-video corpus (docs/data_format.md).
# The floating hand performs Box and the atomic interactions with human-like variability; episodes are
# written to out/episode_NNNNNN/ (resuming after the last one) and summarized in out/corpus.json.
defaults:
  - record_human_schema
  - _self_

out: ""
episodes: 100
seed: 0
mixture: ["box:0.3", "push:0.2", "lift:0.15", "move:0.2", "push_box:0.15"]  # TASK[:WEIGHT]; [all] = every hand task
rgb: false
image_size: [96, 96]
point_noise: 0.0
point_dropout: 0.0
max_retries: 10
variability:
  noise_max: 0.3
  tail_prob: 0.25
  tail_noise: [0.6, 1.5]
  speed: [0.7, 1.3]
  approach_yaw: 0.4
  approach_height: [-0.03, 0.05]
  extra_hold: 4
  # action variation (retarget_prob, retarget_offset, retarget_every, closure_timing_prob, closure_shift,
  # near_miss_prob, near_miss_offset, regrasp_prob; 0 disables an event): defaults in HumanVariabilityConfig
