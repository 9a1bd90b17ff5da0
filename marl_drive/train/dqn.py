"""Double DQN for every ego on lane actions: epsilon-greedy collection into a replay
buffer, TD(0) targets from the online network's argmax scored by the target network, a hard
target copy every `algo.target_update_interval` updates; with `algo.n_steps=n` each target
sums up to n rewards of its ego first. Shared or per-ego Q networks.

    python -m marl_drive.train.dqn scenario=merge env.n_agents=4 collector.total_frames=100000
"""

from __future__ import annotations

import sys

from omegaconf import DictConfig
from torchrl.data import Categorical

from ..collectors import make_collector
from ..losses import ComposedLoss, dqn_loss, n_step_returns, target_updater, terms_from_config, use_n_step
from ..models import epsilon_greedy, greedy_q_policy, q_network
from ..models.policies import action_spec
from . import common
from .config import ConfigError
from .updates import Optimisers, replay_updates


def main(cfg: DictConfig) -> dict:
    a = cfg.algo
    common.setup_torch(cfg)

    # 1. environment specs (no SUMO yet) -> Q(o, .) per ego, its greedy policy, epsilon-greedy
    env = common.spec_env(cfg)
    if not isinstance(action_spec(env), Categorical):  # (a user's env.factory env may have any actions)
        env.close()
        raise ConfigError(
            f"DQN needs discrete actions, but the env's actions are {type(action_spec(env)).__name__}; "
            "use algo=ppo or algo=sac"
        )
    qnet = q_network(env, common.model_config(cfg))
    greedy = greedy_q_policy(env, qnet)
    explore = epsilon_greedy(env, greedy, eps_init=a.eps_init, eps_end=a.eps_end, annealing_frames=a.eps_anneal_frames)
    spec = action_spec(env)
    env.close()

    # 2. loss: double DQN (TD(0), or n-step returns); finished egos masked; hard target updates
    base = dqn_loss(greedy, spec, gamma=a.gamma, double_dqn=a.double_dqn)
    use_n_step(base, a.n_steps)
    extra = terms_from_config(cfg.loss.extra_terms, {"qnet": qnet, "loss": base})
    loss = ComposedLoss(base, cfg.loss.weights, extra)
    target = target_updater(base, "hard", interval=a.target_update_interval)
    optim = Optimisers.for_loss(loss, {}, lr=a.lr, max_grad_norm=a.max_grad_norm)  # one Adam
    buffer = common.replay_buffer(cfg, a.buffer_size, a.batch_size)  # with the learner, or on Ray

    counters = common.start_or_resume(cfg, lr=a.lr, loss=loss, optim=optim, buffer=buffer)

    def checkpoint_state() -> dict:  # what each checkpoint holds
        return {
            "loss": loss.state_dict(),
            "optim": optim.state_dict(),
            "buffer": buffer.state_dict(),
            "networks": {"qnet": qnet.state_dict()},
        }

    # 3. collection: random actions for the warm-up, then epsilon-greedy
    collector = make_collector(cfg, common.worker_envs(cfg), explore, counters, init_random_frames=a.warmup_frames)
    run = common.start_run(cfg, counters.frames)
    metrics = {}
    try:
        for batch in common.batches(collector, run, counters, checkpoint_state):
            lr = common.anneal_lr(cfg, optim, counters)
            common.count_batch(counters, batch)  # frames, iterations, episodes ended
            buffer.extend(n_step_returns(batch, a.n_steps, a.gamma).reshape(-1).exclude("collector"))
            explore[-1].step(batch.numel())

            # 4. updates from replayed transitions
            losses = {}
            if counters.frames >= a.warmup_frames:
                out = replay_updates(loss, optim, buffer, target, a.updates_per_batch, counters)
                losses = {k: float(v.detach()) for k, v in out.items() if k.startswith("loss")}
            collector.update_policy_weights_()

            # 5. log and checkpoint
            metrics = {**common.episode_metrics(batch), **losses, **lr, "epsilon": float(explore[-1].eps)}
            run.log(metrics, counters)
            if common.end_iteration(run, cfg, counters, checkpoint_state):
                break
    finally:
        collector.shutdown()
        run.close()
    return {"run_dir": str(run.dir), "counters": counters, **metrics}


if __name__ == "__main__":
    from .cli import train

    sys.exit(train(sys.argv[1:], algo="dqn"))
