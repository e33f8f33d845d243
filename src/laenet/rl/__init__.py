"""laenet's GAE-PPO / MAPPO trainer for a population of P runs at once (one run: P = 1), one concern per module,
imports one way (each imports only those above):

* :mod:`laenet.rl.config`: :class:`~laenet.rl.config.PPOConfig`, the settings;
* :mod:`laenet.rl.normalize`: running observation statistics and reward scaling, per member;
* :mod:`laenet.rl.agent`: the tanh MLPs and the actor-critic :class:`~laenet.rl.agent.Agent` (one member);
* :mod:`laenet.rl.set_agent`: the permutation-invariant set network;
* :mod:`laenet.rl.population`: P agents as stacked parameters and their batched forward passes;
* :mod:`laenet.rl.gae`: generalised advantage estimation;
* :mod:`laenet.rl.loss`: the PPO loss of every member's :class:`~laenet.rl.loss.Minibatch` (its gradient by autograd);
* :mod:`laenet.rl.policy_io`: the trained policy and its file;
* :mod:`laenet.rl.reward_check`: a reward function's errors as one line;
* :mod:`laenet.rl.rundir`: the run directory (config, metrics, checkpoint, policy, TensorBoard);
* :mod:`laenet.rl.rollout`: the members, their rollouts and minibatches;
* :mod:`laenet.rl.ppo`: :class:`~laenet.rl.ppo.PPOTrainer`, the algorithm;
* :mod:`laenet.rl.trainer`: :func:`~laenet.rl.trainer.train` and :func:`~laenet.rl.trainer.train_population`, runs
  with their folders;
* :mod:`laenet.rl.methods`: every method by name (baselines, the offline plan, a trained run folder);
* :mod:`laenet.rl.torchrl_ppo`: TorchRL's own PPO on laenet's TorchRL adapter, the outside reference.
"""
