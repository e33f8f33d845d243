"""laenet's GAE-PPO / MAPPO trainer, one concern per module, imports one way (each imports only those above):

* :mod:`laenet.rl.config`: :class:`~laenet.rl.config.PPOConfig`, the settings;
* :mod:`laenet.rl.normalize`: running observation statistics and reward scaling;
* :mod:`laenet.rl.agent`: the tanh MLPs and the actor-critic :class:`~laenet.rl.agent.Agent`;
* :mod:`laenet.rl.set_agent`: the permutation-invariant set network;
* :mod:`laenet.rl.gae`: generalised advantage estimation;
* :mod:`laenet.rl.loss`: the PPO loss of a named :class:`~laenet.rl.loss.Minibatch`;
* :mod:`laenet.rl.fast_grad`: the loss's gradient by hand (the fast path) and by autograd;
* :mod:`laenet.rl.policy_io`: the trained policy and its file;
* :mod:`laenet.rl.reward_check`: a reward function's errors as one line;
* :mod:`laenet.rl.rundir`: the run directory (config, metrics, checkpoint, policy, TensorBoard);
* :mod:`laenet.rl.trainer`: :class:`~laenet.rl.trainer.PPOTrainer` and :func:`~laenet.rl.trainer.train`;
* :mod:`laenet.rl.methods`: every method by name (baselines, the offline plan, a trained run folder);
* :mod:`laenet.rl.torchrl_ppo`: TorchRL's own PPO on laenet's TorchRL adapter, the outside reference.
"""
