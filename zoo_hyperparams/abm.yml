# ABM (Siegel et al. 2020, "Keep doing what worked") on the tasks of the CRR paper's tables 5 and 7, in rl-zoo's format.
#   python -m sb3_crr.zoo train --algo abm --env dm_control/cartpole-swingup-v0 -conf zoo_hyperparams/abm.yml
# The CRR paper's settings for this baseline (appendix A.4; table 4 of Siegel et al.): CRR's optimiser, batch and
# networks with a Gaussian policy head (n_components=1), the prior network at Adam 1e-4, 20 action samples,
# E-step KL bound epsilon 0.1, M-step bounds 5e-3 on the mean and 1e-5 on the covariance. The duals learn at
# Adam 1e-2 (Acme's MPO; policy_kwargs dual_learning_rate).
# n_timesteps counts gradient steps; datasets as in crr.yml.

# Any other env: give it a dataset with --dataset.
default:
  policy: MlpPolicy
  n_timesteps: !!float 1e6
  learning_rate: !!float 1e-4
  batch_size: 1024
  gamma: 0.99
  n_action_samples: 20
  epsilon: 0.1
  epsilon_mean: !!float 5e-3
  epsilon_std: !!float 1e-5
  target_update_interval: 100
  max_grad_norm: 40.0
  policy_kwargs: "dict(net_arch='paper', n_components=1, n_atoms=21, v_min=0.0, v_max=100.0, n_critics=1)"

dm_control/cartpole-swingup-v0:
  policy: MlpPolicy
  n_timesteps: !!float 1e6
  learning_rate: !!float 1e-4
  batch_size: 1024
  gamma: 0.99
  n_action_samples: 20
  epsilon: 0.1
  epsilon_mean: !!float 5e-3
  epsilon_std: !!float 1e-5
  target_update_interval: 100
  max_grad_norm: 40.0
  policy_kwargs: "dict(net_arch='paper', n_components=1, n_atoms=21, v_min=0.0, v_max=100.0, n_critics=1)"
  env_wrapper: sb3_crr.envs.Float32FlatObservation
  dataset: dm_control/cartpole-swingup-v0

dm_control/finger-turn_hard-v0:
  policy: MlpPolicy
  n_timesteps: !!float 1e6
  learning_rate: !!float 1e-4
  batch_size: 1024
  gamma: 0.99
  n_action_samples: 20
  epsilon: 0.1
  epsilon_mean: !!float 5e-3
  epsilon_std: !!float 1e-5
  target_update_interval: 100
  max_grad_norm: 40.0
  policy_kwargs: "dict(net_arch='paper', n_components=1, n_atoms=21, v_min=0.0, v_max=100.0, n_critics=1)"
  env_wrapper: sb3_crr.envs.Float32FlatObservation
  dataset: datasets/finger-turn_hard.npz

dm_control/walker-stand-v0:
  policy: MlpPolicy
  n_timesteps: !!float 1e6
  learning_rate: !!float 1e-4
  batch_size: 1024
  gamma: 0.99
  n_action_samples: 20
  epsilon: 0.1
  epsilon_mean: !!float 5e-3
  epsilon_std: !!float 1e-5
  target_update_interval: 100
  max_grad_norm: 40.0
  policy_kwargs: "dict(net_arch='paper', n_components=1, n_atoms=21, v_min=0.0, v_max=100.0, n_critics=1)"
  env_wrapper: sb3_crr.envs.Float32FlatObservation
  dataset: datasets/walker-stand.npz

dm_control/walker-walk-v0:
  policy: MlpPolicy
  n_timesteps: !!float 1e6
  learning_rate: !!float 1e-4
  batch_size: 1024
  gamma: 0.99
  n_action_samples: 20
  epsilon: 0.1
  epsilon_mean: !!float 5e-3
  epsilon_std: !!float 1e-5
  target_update_interval: 100
  max_grad_norm: 40.0
  policy_kwargs: "dict(net_arch='paper', n_components=1, n_atoms=21, v_min=0.0, v_max=100.0, n_critics=1)"
  env_wrapper: sb3_crr.envs.Float32FlatObservation
  dataset: datasets/walker-walk.npz

dm_control/cheetah-run-v0:
  policy: MlpPolicy
  n_timesteps: !!float 1e6
  learning_rate: !!float 1e-4
  batch_size: 1024
  gamma: 0.99
  n_action_samples: 20
  epsilon: 0.1
  epsilon_mean: !!float 5e-3
  epsilon_std: !!float 1e-5
  target_update_interval: 100
  max_grad_norm: 40.0
  policy_kwargs: "dict(net_arch='paper', n_components=1, n_atoms=21, v_min=0.0, v_max=100.0, n_critics=1)"
  env_wrapper: sb3_crr.envs.Float32FlatObservation
  dataset: datasets/cheetah-run.npz

dm_control/fish-swim-v0:
  policy: MlpPolicy
  n_timesteps: !!float 1e6
  learning_rate: !!float 1e-4
  batch_size: 1024
  gamma: 0.99
  n_action_samples: 20
  epsilon: 0.1
  epsilon_mean: !!float 5e-3
  epsilon_std: !!float 1e-5
  target_update_interval: 100
  max_grad_norm: 40.0
  policy_kwargs: "dict(net_arch='paper', n_components=1, n_atoms=21, v_min=0.0, v_max=100.0, n_critics=1)"
  env_wrapper: sb3_crr.envs.Float32FlatObservation
  dataset: datasets/fish-swim.npz

dm_control/manipulator-insert_ball-v0:
  policy: MlpPolicy
  n_timesteps: !!float 1e6
  learning_rate: !!float 1e-4
  batch_size: 1024
  gamma: 0.99
  n_action_samples: 20
  epsilon: 0.1
  epsilon_mean: !!float 5e-3
  epsilon_std: !!float 1e-5
  target_update_interval: 100
  max_grad_norm: 40.0
  policy_kwargs: "dict(net_arch='paper', n_components=1, n_atoms=21, v_min=0.0, v_max=100.0, n_critics=1)"
  env_wrapper: sb3_crr.envs.Float32FlatObservation
  dataset: datasets/manipulator-insert_ball.npz

dm_control/manipulator-insert_peg-v0:
  policy: MlpPolicy
  n_timesteps: !!float 1e6
  learning_rate: !!float 1e-4
  batch_size: 1024
  gamma: 0.99
  n_action_samples: 20
  epsilon: 0.1
  epsilon_mean: !!float 5e-3
  epsilon_std: !!float 1e-5
  target_update_interval: 100
  max_grad_norm: 40.0
  policy_kwargs: "dict(net_arch='paper', n_components=1, n_atoms=21, v_min=0.0, v_max=100.0, n_critics=1)"
  env_wrapper: sb3_crr.envs.Float32FlatObservation
  dataset: datasets/manipulator-insert_peg.npz

dm_control/humanoid-run-v0:
  policy: MlpPolicy
  n_timesteps: !!float 1e6
  learning_rate: !!float 1e-4
  batch_size: 1024
  gamma: 0.99
  n_action_samples: 20
  epsilon: 0.1
  epsilon_mean: !!float 5e-3
  epsilon_std: !!float 1e-5
  target_update_interval: 100
  max_grad_norm: 40.0
  policy_kwargs: "dict(net_arch='paper', n_components=1, n_atoms=21, v_min=0.0, v_max=100.0, n_critics=1)"
  env_wrapper: sb3_crr.envs.Float32FlatObservation
  dataset: datasets/humanoid-run.npz

# Locomotion (table 7): RABM, ABM with recurrent policies on sequences, as crr.yml's recurrent entries (the same
# datasets, Dict observations kept with env_wrapper null, batch_size 128 windows of 40 steps, A.4.2), with ABM's
# settings above; net_arch 'paper' is the torso and neck, 2 x LSTM(1024), then the heads, for the actor, the critic
# and the prior alike. Humanoid Corridor has no shimmy id.

# table 7, Humanoid Gaps: RABM 94 ± 9
dm_control/CmuHumanoidRunGaps-v0:
  policy: MultiInputLstmPolicy
  n_timesteps: !!float 1e6
  learning_rate: !!float 1e-4
  batch_size: 128
  sequence_length: 40
  gamma: 0.99
  n_action_samples: 20
  epsilon: 0.1
  epsilon_mean: !!float 5e-3
  epsilon_std: !!float 1e-5
  target_update_interval: 100
  max_grad_norm: 40.0
  env_wrapper: null
  policy_kwargs: "dict(net_arch='paper', n_components=1, n_atoms=21, v_min=0.0, v_max=100.0, n_critics=1)"
  dataset: datasets/humanoid_gaps.npz

# table 7, Humanoid Walls: RABM 131 ± 25
dm_control/CmuHumanoidRunWalls-v0:
  policy: MultiInputLstmPolicy
  n_timesteps: !!float 1e6
  learning_rate: !!float 1e-4
  batch_size: 128
  sequence_length: 40
  gamma: 0.99
  n_action_samples: 20
  epsilon: 0.1
  epsilon_mean: !!float 5e-3
  epsilon_std: !!float 1e-5
  target_update_interval: 100
  max_grad_norm: 40.0
  env_wrapper: null
  policy_kwargs: "dict(net_arch='paper', n_components=1, n_atoms=21, v_min=0.0, v_max=100.0, n_critics=1)"
  dataset: datasets/humanoid_walls.npz

# table 7, Rodent Gaps: RABM 420 ± 70
dm_control/RodentRunGaps-v0:
  policy: MultiInputLstmPolicy
  n_timesteps: !!float 1e6
  learning_rate: !!float 1e-4
  batch_size: 128
  sequence_length: 40
  gamma: 0.99
  n_action_samples: 20
  epsilon: 0.1
  epsilon_mean: !!float 5e-3
  epsilon_std: !!float 1e-5
  target_update_interval: 100
  max_grad_norm: 40.0
  env_wrapper: null
  policy_kwargs: "dict(net_arch='paper', n_components=1, n_atoms=21, v_min=0.0, v_max=100.0, n_critics=1)"
  dataset: datasets/rodent_gaps.npz

# table 7, Rodent Escape: RABM 441 ± 16
dm_control/RodentEscapeBowl-v0:
  policy: MultiInputLstmPolicy
  n_timesteps: !!float 1e6
  learning_rate: !!float 1e-4
  batch_size: 128
  sequence_length: 40
  gamma: 0.99
  n_action_samples: 20
  epsilon: 0.1
  epsilon_mean: !!float 5e-3
  epsilon_std: !!float 1e-5
  target_update_interval: 100
  max_grad_norm: 40.0
  env_wrapper: null
  policy_kwargs: "dict(net_arch='paper', n_components=1, n_atoms=21, v_min=0.0, v_max=100.0, n_critics=1)"
  dataset: datasets/rodent_escape.npz

# table 7, Rodent Mazes: RABM 478 ± 7 (the row's best)
dm_control/RodentMazeForage-v0:
  policy: MultiInputLstmPolicy
  n_timesteps: !!float 1e6
  learning_rate: !!float 1e-4
  batch_size: 128
  sequence_length: 40
  gamma: 0.99
  n_action_samples: 20
  epsilon: 0.1
  epsilon_mean: !!float 5e-3
  epsilon_std: !!float 1e-5
  target_update_interval: 100
  max_grad_norm: 40.0
  env_wrapper: null
  policy_kwargs: "dict(net_arch='paper', n_components=1, n_atoms=21, v_min=0.0, v_max=100.0, n_critics=1)"
  dataset: datasets/rodent_mazes.npz

# table 7, Rodent Two Tap: RABM 598 ± 2
dm_control/RodentTwoTouch-v0:
  policy: MultiInputLstmPolicy
  n_timesteps: !!float 1e6
  learning_rate: !!float 1e-4
  batch_size: 128
  sequence_length: 40
  gamma: 0.99
  n_action_samples: 20
  epsilon: 0.1
  epsilon_mean: !!float 5e-3
  epsilon_std: !!float 1e-5
  target_update_interval: 100
  max_grad_norm: 40.0
  env_wrapper: null
  policy_kwargs: "dict(net_arch='paper', n_components=1, n_atoms=21, v_min=0.0, v_max=100.0, n_critics=1)"
  dataset: datasets/rodent_two_touch.npz
