# BC (CRR with filter: bc: every logged action has weight 1) on the tasks of the paper's table 5, in rl-zoo's format.
#   python -m sb3_crr.zoo train --algo bc --env dm_control/cartpole-swingup-v0 -conf zoo_hyperparams/bc.yml
# Same networks, optimiser, batch, raw observations and datasets as crr.yml; BC acts without CWP. n_timesteps counts
# gradient steps.

default:
  policy: MlpPolicy
  n_timesteps: !!float 1e6
  learning_rate: !!float 1e-4
  batch_size: 1024
  gamma: 0.99
  normalize_observations: false
  target_update_interval: 100
  max_grad_norm: 40.0
  policy_kwargs: "dict(net_arch='paper', n_components=5, n_atoms=21, v_min=0.0, v_max=100.0, n_critics=1)"
  filter: bc
  acting_mode: deterministic

dm_control/cartpole-swingup-v0:
  policy: MlpPolicy
  n_timesteps: !!float 1e6
  learning_rate: !!float 1e-4
  batch_size: 1024
  gamma: 0.99
  normalize_observations: false
  target_update_interval: 100
  max_grad_norm: 40.0
  env_wrapper: sb3_crr.envs.Float32FlatObservation
  policy_kwargs: "dict(net_arch='paper', n_components=5, n_atoms=21, v_min=0.0, v_max=100.0, n_critics=1)"
  filter: bc
  acting_mode: deterministic
  dataset: dm_control/cartpole-swingup-v0

dm_control/finger-turn_hard-v0:
  policy: MlpPolicy
  n_timesteps: !!float 1e6
  learning_rate: !!float 1e-4
  batch_size: 1024
  gamma: 0.99
  normalize_observations: false
  target_update_interval: 100
  max_grad_norm: 40.0
  env_wrapper: sb3_crr.envs.Float32FlatObservation
  policy_kwargs: "dict(net_arch='paper', n_components=5, n_atoms=21, v_min=0.0, v_max=100.0, n_critics=1)"
  filter: bc
  acting_mode: deterministic
  dataset: datasets/finger-turn_hard.npz

dm_control/walker-stand-v0:
  policy: MlpPolicy
  n_timesteps: !!float 1e6
  learning_rate: !!float 1e-4
  batch_size: 1024
  gamma: 0.99
  normalize_observations: false
  target_update_interval: 100
  max_grad_norm: 40.0
  env_wrapper: sb3_crr.envs.Float32FlatObservation
  policy_kwargs: "dict(net_arch='paper', n_components=5, n_atoms=21, v_min=0.0, v_max=100.0, n_critics=1)"
  filter: bc
  acting_mode: deterministic
  dataset: datasets/walker-stand.npz

dm_control/walker-walk-v0:
  policy: MlpPolicy
  n_timesteps: !!float 1e6
  learning_rate: !!float 1e-4
  batch_size: 1024
  gamma: 0.99
  normalize_observations: false
  target_update_interval: 100
  max_grad_norm: 40.0
  env_wrapper: sb3_crr.envs.Float32FlatObservation
  policy_kwargs: "dict(net_arch='paper', n_components=5, n_atoms=21, v_min=0.0, v_max=100.0, n_critics=1)"
  filter: bc
  acting_mode: deterministic
  dataset: datasets/walker-walk.npz

dm_control/cheetah-run-v0:
  policy: MlpPolicy
  n_timesteps: !!float 1e6
  learning_rate: !!float 1e-4
  batch_size: 1024
  gamma: 0.99
  normalize_observations: false
  target_update_interval: 100
  max_grad_norm: 40.0
  env_wrapper: sb3_crr.envs.Float32FlatObservation
  policy_kwargs: "dict(net_arch='paper', n_components=5, n_atoms=21, v_min=0.0, v_max=100.0, n_critics=1)"
  filter: bc
  acting_mode: deterministic
  dataset: datasets/cheetah-run.npz

dm_control/fish-swim-v0:
  policy: MlpPolicy
  n_timesteps: !!float 1e6
  learning_rate: !!float 1e-4
  batch_size: 1024
  gamma: 0.99
  normalize_observations: false
  target_update_interval: 100
  max_grad_norm: 40.0
  env_wrapper: sb3_crr.envs.Float32FlatObservation
  policy_kwargs: "dict(net_arch='paper', n_components=5, n_atoms=21, v_min=0.0, v_max=100.0, n_critics=1)"
  filter: bc
  acting_mode: deterministic
  dataset: datasets/fish-swim.npz

dm_control/manipulator-insert_ball-v0:
  policy: MlpPolicy
  n_timesteps: !!float 1e6
  learning_rate: !!float 1e-4
  batch_size: 1024
  gamma: 0.99
  normalize_observations: false
  target_update_interval: 100
  max_grad_norm: 40.0
  env_wrapper: sb3_crr.envs.Float32FlatObservation
  policy_kwargs: "dict(net_arch='paper', n_components=5, n_atoms=21, v_min=0.0, v_max=100.0, n_critics=1)"
  filter: bc
  acting_mode: deterministic
  dataset: datasets/manipulator-insert_ball.npz

dm_control/manipulator-insert_peg-v0:
  policy: MlpPolicy
  n_timesteps: !!float 1e6
  learning_rate: !!float 1e-4
  batch_size: 1024
  gamma: 0.99
  normalize_observations: false
  target_update_interval: 100
  max_grad_norm: 40.0
  env_wrapper: sb3_crr.envs.Float32FlatObservation
  policy_kwargs: "dict(net_arch='paper', n_components=5, n_atoms=21, v_min=0.0, v_max=100.0, n_critics=1)"
  filter: bc
  acting_mode: deterministic
  dataset: datasets/manipulator-insert_peg.npz

dm_control/humanoid-run-v0:
  policy: MlpPolicy
  n_timesteps: !!float 1e6
  learning_rate: !!float 1e-4
  batch_size: 1024
  gamma: 0.99
  normalize_observations: false
  target_update_interval: 100
  max_grad_norm: 40.0
  env_wrapper: sb3_crr.envs.Float32FlatObservation
  policy_kwargs: "dict(net_arch='paper', n_components=5, n_atoms=21, v_min=0.0, v_max=100.0, n_critics=1)"
  filter: bc
  acting_mode: deterministic
  dataset: datasets/humanoid-run.npz
