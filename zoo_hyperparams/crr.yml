# CRR hyperparameters in rl-zoo's format, one entry per task of the paper's tables 5 and 7 (Wang et al. 2020) and per
# gymnasium-robotics stand-in for its manipulation suite (table 6).
#   python -m sb3_crr.zoo train --algo crr --env dm_control/cartpole-swingup-v0 -conf zoo_hyperparams/crr.yml
# Each entry is the CRR variant that won its row of table 5 (CRR columns; the CWP columns act with
# acting_mode: cwp): binary / binary max on the easy tasks, exp on the hard ones (cheetah run, manipulator
# insert peg, humanoid run). "binary" is filter: binary + advantage: mean, "binary max" is filter: binary
# + advantage: max, "exp" is filter: exp + advantage: mean (paper table 1).
# Paper settings (appendix A.4.2 and DeepMind's reference code): Adam 1e-4 for actor and critic, batch 1024,
# m = 4 action samples, beta = 1, one-step TD (n_step: 1), targets copied every 100 steps, gradient norm clipped at 40,
# 21 atoms on [0, 100] (policy_kwargs n_atoms / v_min / v_max), the LayerNorm residual networks
# (net_arch: "paper"), a 5-component Gaussian mixture policy and raw observations (normalize_observations: false).
# n_timesteps counts gradient steps (CRR never steps the env); the paper does not state its number of
# learner steps (it evaluates a snapshot every 50,000): 1e6 is our budget. Pass --eval-freq 50000.
# dataset: a .npz / .hdf5 / .pkl path, a Minari dataset directory or id, or the id of a dataset embedded
# in sb3_crr (dm_control/cartpole-swingup-v0 only); --dataset on the command line overrides it. The
# RL Unplugged datasets of the paper are not bundled: make one with
#   python -m sb3_crr collect --env dm_control/walker-walk-v0 --out datasets/walker-walk.npz
# env_wrapper flattens dm-control's Dict float64 observations into one float32 vector.

# Any other env: binary max with the paper's settings; give it a dataset with --dataset.
default:
  policy: MlpPolicy
  n_timesteps: !!float 1e6
  learning_rate: !!float 1e-4
  batch_size: 1024
  gamma: 0.99
  normalize_observations: false
  beta: 1.0
  n_action_samples: 4
  n_step: 1
  target_update_interval: 100
  max_grad_norm: 40.0
  policy_kwargs: "dict(net_arch='paper', n_components=5, n_atoms=21, v_min=0.0, v_max=100.0, n_critics=1)"
  filter: binary
  advantage: max
  acting_mode: cwp

# table 5: binary 860 (binary max 858)
dm_control/cartpole-swingup-v0:
  policy: MlpPolicy
  n_timesteps: !!float 1e6
  learning_rate: !!float 1e-4
  batch_size: 1024
  gamma: 0.99
  normalize_observations: false
  beta: 1.0
  n_action_samples: 4
  n_step: 1
  target_update_interval: 100
  max_grad_norm: 40.0
  env_wrapper: sb3_crr.envs.Float32FlatObservation
  policy_kwargs: "dict(net_arch='paper', n_components=5, n_atoms=21, v_min=0.0, v_max=100.0, n_critics=1)"
  filter: binary
  advantage: mean
  acting_mode: cwp
  dataset: dm_control/cartpole-swingup-v0

# table 5: binary max 833
dm_control/finger-turn_hard-v0:
  policy: MlpPolicy
  n_timesteps: !!float 1e6
  learning_rate: !!float 1e-4
  batch_size: 1024
  gamma: 0.99
  normalize_observations: false
  beta: 1.0
  n_action_samples: 4
  n_step: 1
  target_update_interval: 100
  max_grad_norm: 40.0
  env_wrapper: sb3_crr.envs.Float32FlatObservation
  policy_kwargs: "dict(net_arch='paper', n_components=5, n_atoms=21, v_min=0.0, v_max=100.0, n_critics=1)"
  filter: binary
  advantage: max
  acting_mode: cwp
  dataset: datasets/finger-turn_hard.npz

# table 5: binary max 929 (D4PG 929)
dm_control/walker-stand-v0:
  policy: MlpPolicy
  n_timesteps: !!float 1e6
  learning_rate: !!float 1e-4
  batch_size: 1024
  gamma: 0.99
  normalize_observations: false
  beta: 1.0
  n_action_samples: 4
  n_step: 1
  target_update_interval: 100
  max_grad_norm: 40.0
  env_wrapper: sb3_crr.envs.Float32FlatObservation
  policy_kwargs: "dict(net_arch='paper', n_components=5, n_atoms=21, v_min=0.0, v_max=100.0, n_critics=1)"
  filter: binary
  advantage: max
  acting_mode: cwp
  dataset: datasets/walker-stand.npz

# table 5: binary max 951
dm_control/walker-walk-v0:
  policy: MlpPolicy
  n_timesteps: !!float 1e6
  learning_rate: !!float 1e-4
  batch_size: 1024
  gamma: 0.99
  normalize_observations: false
  beta: 1.0
  n_action_samples: 4
  n_step: 1
  target_update_interval: 100
  max_grad_norm: 40.0
  env_wrapper: sb3_crr.envs.Float32FlatObservation
  policy_kwargs: "dict(net_arch='paper', n_components=5, n_atoms=21, v_min=0.0, v_max=100.0, n_critics=1)"
  filter: binary
  advantage: max
  acting_mode: cwp
  dataset: datasets/walker-walk.npz

# table 5: exp 577
dm_control/cheetah-run-v0:
  policy: MlpPolicy
  n_timesteps: !!float 1e6
  learning_rate: !!float 1e-4
  batch_size: 1024
  gamma: 0.99
  normalize_observations: false
  beta: 1.0
  n_action_samples: 4
  n_step: 1
  target_update_interval: 100
  max_grad_norm: 40.0
  env_wrapper: sb3_crr.envs.Float32FlatObservation
  policy_kwargs: "dict(net_arch='paper', n_components=5, n_atoms=21, v_min=0.0, v_max=100.0, n_critics=1)"
  filter: exp
  advantage: mean
  acting_mode: cwp
  dataset: datasets/cheetah-run.npz

# table 5: binary max no-CWP 599 (binary max 596)
dm_control/fish-swim-v0:
  policy: MlpPolicy
  n_timesteps: !!float 1e6
  learning_rate: !!float 1e-4
  batch_size: 1024
  gamma: 0.99
  normalize_observations: false
  beta: 1.0
  n_action_samples: 4
  n_step: 1
  target_update_interval: 100
  max_grad_norm: 40.0
  env_wrapper: sb3_crr.envs.Float32FlatObservation
  policy_kwargs: "dict(net_arch='paper', n_components=5, n_atoms=21, v_min=0.0, v_max=100.0, n_critics=1)"
  filter: binary
  advantage: max
  acting_mode: deterministic
  dataset: datasets/fish-swim.npz

# table 5: binary 654
dm_control/manipulator-insert_ball-v0:
  policy: MlpPolicy
  n_timesteps: !!float 1e6
  learning_rate: !!float 1e-4
  batch_size: 1024
  gamma: 0.99
  normalize_observations: false
  beta: 1.0
  n_action_samples: 4
  n_step: 1
  target_update_interval: 100
  max_grad_norm: 40.0
  env_wrapper: sb3_crr.envs.Float32FlatObservation
  policy_kwargs: "dict(net_arch='paper', n_components=5, n_atoms=21, v_min=0.0, v_max=100.0, n_critics=1)"
  filter: binary
  advantage: mean
  acting_mode: cwp
  dataset: datasets/manipulator-insert_ball.npz

# table 5: exp 387
dm_control/manipulator-insert_peg-v0:
  policy: MlpPolicy
  n_timesteps: !!float 1e6
  learning_rate: !!float 1e-4
  batch_size: 1024
  gamma: 0.99
  normalize_observations: false
  beta: 1.0
  n_action_samples: 4
  n_step: 1
  target_update_interval: 100
  max_grad_norm: 40.0
  env_wrapper: sb3_crr.envs.Float32FlatObservation
  policy_kwargs: "dict(net_arch='paper', n_components=5, n_atoms=21, v_min=0.0, v_max=100.0, n_critics=1)"
  filter: exp
  advantage: mean
  acting_mode: cwp
  dataset: datasets/manipulator-insert_peg.npz

# table 5: exp 586 (exp no-CWP 586)
dm_control/humanoid-run-v0:
  policy: MlpPolicy
  n_timesteps: !!float 1e6
  learning_rate: !!float 1e-4
  batch_size: 1024
  gamma: 0.99
  normalize_observations: false
  beta: 1.0
  n_action_samples: 4
  n_step: 1
  target_update_interval: 100
  max_grad_norm: 40.0
  env_wrapper: sb3_crr.envs.Float32FlatObservation
  policy_kwargs: "dict(net_arch='paper', n_components=5, n_atoms=21, v_min=0.0, v_max=100.0, n_critics=1)"
  filter: exp
  advantage: mean
  acting_mode: cwp
  dataset: datasets/humanoid-run.npz

# gymnasium-robotics tasks (pip install "sb3-crr[robotics]"): the default recipe (binary max, CWP, the paper's
# settings) with a critic support that covers each task's values, Q in [r_min, r_max] / (1 - gamma) (time limits
# bootstrap). Goal envs keep their Dict observations for MultiInputPolicy (Float32Observation: float32 arrays,
# nested Dicts as keys "outer/inner"); the others are flattened.

# sparse rewards in {-1, 0}: Q in [-100, 0]. No public offline dataset: make one with collect, pass --dataset.
FetchPush-v4:
  policy: MultiInputPolicy
  n_timesteps: !!float 1e6
  learning_rate: !!float 1e-4
  batch_size: 1024
  gamma: 0.99
  normalize_observations: false
  beta: 1.0
  n_action_samples: 4
  n_step: 1
  target_update_interval: 100
  max_grad_norm: 40.0
  env_wrapper: sb3_crr.envs.Float32Observation
  policy_kwargs: "dict(net_arch='paper', n_components=5, n_atoms=21, v_min=-100.0, v_max=0.0, n_critics=1)"
  filter: binary
  advantage: max
  acting_mode: cwp

# dense rewards up to about 20 per step (D4RL's expert return is 2880 over 200 steps); scaled by 0.05 they stay
# below 1, so Q < 87 over the 200-step episodes, and the small negative terms stay above -10.
AdroitHandDoor-v1:
  policy: MlpPolicy
  n_timesteps: !!float 1e6
  learning_rate: !!float 1e-4
  batch_size: 1024
  gamma: 0.99
  normalize_observations: false
  beta: 1.0
  n_action_samples: 4
  n_step: 1
  target_update_interval: 100
  max_grad_norm: 40.0
  reward_scale: 0.05
  env_wrapper: sb3_crr.envs.Float32FlatObservation
  policy_kwargs: "dict(net_arch='paper', n_components=5, n_atoms=51, v_min=-10.0, v_max=100.0, n_critics=1)"
  filter: binary
  advantage: max
  acting_mode: cwp
  dataset: D4RL/door/human-v2

# dense rewards exp(-distance to the goal) in (0, 1]: Q in [0, 100]. Our dataset: SAC's replay, 25,000 steps
# (benchmarks/results/robotics.md).
PointMaze_UMazeDense-v3:
  policy: MlpPolicy
  n_timesteps: !!float 1e6
  learning_rate: !!float 1e-4
  batch_size: 1024
  gamma: 0.99
  normalize_observations: false
  beta: 1.0
  n_action_samples: 4
  n_step: 1
  target_update_interval: 100
  max_grad_norm: 40.0
  env_wrapper: sb3_crr.envs.Float32FlatObservation
  policy_kwargs: "dict(net_arch='paper', n_components=5, n_atoms=21, v_min=0.0, v_max=100.0, n_critics=1)"
  filter: binary
  advantage: max
  acting_mode: cwp
  dataset: benchmarks/data/pointmaze_umaze_dense.npz

# a reward of 1 per subtask completed, 4 subtasks: Q in [0, 4].
FrankaKitchen-v1:
  policy: MultiInputPolicy
  n_timesteps: !!float 1e6
  learning_rate: !!float 1e-4
  batch_size: 1024
  gamma: 0.99
  normalize_observations: false
  beta: 1.0
  n_action_samples: 4
  n_step: 1
  target_update_interval: 100
  max_grad_norm: 40.0
  env_wrapper: sb3_crr.envs.Float32Observation
  policy_kwargs: "dict(net_arch='paper', n_components=5, n_atoms=21, v_min=0.0, v_max=5.0, n_critics=1)"
  filter: binary
  advantage: max
  acting_mode: cwp
  dataset: D4RL/kitchen/mixed-v2

# Locomotion (table 7): the paper's agents there are recurrent (RCRR) and see egocentric camera images with
# proprioception. MultiInputLstmPolicy keeps the Dict observation (env_wrapper: null, no flattening; SB3 moves
# the images to channels-first); its image encoder is SB3's CombinedExtractor (NatureCNN), not the paper's ResNet.
# Sequences: batch_size counts windows (128, A.4.2) of sequence_length 40 steps (RL Unplugged's locomotion sequence
# datasets hold 40-step windows); net_arch 'paper' is the torso and neck, 2 x LSTM(1024), then the heads.
# Humanoid Corridor has no shimmy id. Each entry is the RCRR column that won its row (CWP or not).

# table 7, Humanoid Gaps: RCRR exp 546 (exp no-CWP 537)
dm_control/CmuHumanoidRunGaps-v0:
  policy: MultiInputLstmPolicy
  n_timesteps: !!float 1e6
  learning_rate: !!float 1e-4
  batch_size: 128
  sequence_length: 40
  gamma: 0.99
  normalize_observations: false
  beta: 1.0
  n_action_samples: 4
  n_step: 1
  target_update_interval: 100
  max_grad_norm: 40.0
  env_wrapper: null
  policy_kwargs: "dict(net_arch='paper', n_components=5, n_atoms=21, v_min=0.0, v_max=100.0, n_critics=1)"
  filter: exp
  advantage: mean
  acting_mode: cwp
  dataset: datasets/humanoid_gaps.npz

# table 7, Humanoid Walls: RCRR exp 422 (exp no-CWP 371)
dm_control/CmuHumanoidRunWalls-v0:
  policy: MultiInputLstmPolicy
  n_timesteps: !!float 1e6
  learning_rate: !!float 1e-4
  batch_size: 128
  sequence_length: 40
  gamma: 0.99
  normalize_observations: false
  beta: 1.0
  n_action_samples: 4
  n_step: 1
  target_update_interval: 100
  max_grad_norm: 40.0
  env_wrapper: null
  policy_kwargs: "dict(net_arch='paper', n_components=5, n_atoms=21, v_min=0.0, v_max=100.0, n_critics=1)"
  filter: exp
  advantage: mean
  acting_mode: cwp
  dataset: datasets/humanoid_walls.npz

# table 7, Rodent Gaps: RCRR exp 957 (exp no-CWP 941)
dm_control/RodentRunGaps-v0:
  policy: MultiInputLstmPolicy
  n_timesteps: !!float 1e6
  learning_rate: !!float 1e-4
  batch_size: 128
  sequence_length: 40
  gamma: 0.99
  normalize_observations: false
  beta: 1.0
  n_action_samples: 4
  n_step: 1
  target_update_interval: 100
  max_grad_norm: 40.0
  env_wrapper: null
  policy_kwargs: "dict(net_arch='paper', n_components=5, n_atoms=21, v_min=0.0, v_max=100.0, n_critics=1)"
  filter: exp
  advantage: mean
  acting_mode: cwp
  dataset: datasets/rodent_gaps.npz

# table 7, Rodent Escape: RCRR binary max no-CWP 501 (with CWP 499)
dm_control/RodentEscapeBowl-v0:
  policy: MultiInputLstmPolicy
  n_timesteps: !!float 1e6
  learning_rate: !!float 1e-4
  batch_size: 128
  sequence_length: 40
  gamma: 0.99
  normalize_observations: false
  beta: 1.0
  n_action_samples: 4
  n_step: 1
  target_update_interval: 100
  max_grad_norm: 40.0
  env_wrapper: null
  policy_kwargs: "dict(net_arch='paper', n_components=5, n_atoms=21, v_min=0.0, v_max=100.0, n_critics=1)"
  filter: binary
  advantage: max
  acting_mode: deterministic
  dataset: datasets/rodent_escape.npz

# table 7, Rodent Mazes: RCRR exp no-CWP 471 (RABM 478 is the row's best)
dm_control/RodentMazeForage-v0:
  policy: MultiInputLstmPolicy
  n_timesteps: !!float 1e6
  learning_rate: !!float 1e-4
  batch_size: 128
  sequence_length: 40
  gamma: 0.99
  normalize_observations: false
  beta: 1.0
  n_action_samples: 4
  n_step: 1
  target_update_interval: 100
  max_grad_norm: 40.0
  env_wrapper: null
  policy_kwargs: "dict(net_arch='paper', n_components=5, n_atoms=21, v_min=0.0, v_max=100.0, n_critics=1)"
  filter: exp
  advantage: mean
  acting_mode: deterministic
  dataset: datasets/rodent_mazes.npz

# table 7, Rodent Two Tap: RCRR binary 615 (binary no-CWP 615)
dm_control/RodentTwoTouch-v0:
  policy: MultiInputLstmPolicy
  n_timesteps: !!float 1e6
  learning_rate: !!float 1e-4
  batch_size: 128
  sequence_length: 40
  gamma: 0.99
  normalize_observations: false
  beta: 1.0
  n_action_samples: 4
  n_step: 1
  target_update_interval: 100
  max_grad_norm: 40.0
  env_wrapper: null
  policy_kwargs: "dict(net_arch='paper', n_components=5, n_atoms=21, v_min=0.0, v_max=100.0, n_critics=1)"
  filter: binary
  advantage: mean
  acting_mode: cwp
  dataset: datasets/rodent_two_touch.npz
