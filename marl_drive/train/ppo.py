"""PPO for every ego: clipped objective, GAE, entropy bonus. A critic per ego (IPPO) or a
centralised one (MAPPO, `algo=mappo`); shared or per-ego networks (`model.share_params`).

    python -m marl_drive.train.ppo scenario=merge env.n_agents=4 collector.total_frames=100000
"""

from __future__ import annotations

import sys

import torch
from omegaconf import DictConfig

from ..collectors import make_collector
from ..losses import ComposedLoss, ppo_loss, terms_from_config
from ..models import actor_action_key, collection_policy, state_value_critic, stochastic_actor
from . import common
from .updates import Optimisers

ADVANTAGE = ("agents", "advantage")


def networks_and_loss(cfg: DictConfig):
    """Steps 1 and 2 of `main`: the actor and critic for the env's specs, PPO's loss with the
    config's weights and extra terms, and its optimiser -> (actor, base loss, extra terms,
    composed loss, optimisers)."""
    a = cfg.algo
    # 1. environment specs (no SUMO yet) -> actor pi(a|o) and critic V(o) per ego
    env = common.spec_env(cfg)
    model = common.model_config(cfg, centralised_critic=a.centralised_critic)
    actor, critic = stochastic_actor(env, model), state_value_critic(env, model)
    action_key = actor_action_key(env, model)
    env.close()

    # 2. loss: clipped PPO + entropy bonus + value loss, plus any user terms; finished egos masked
    base = ppo_loss(
        actor,
        critic,
        gamma=a.gamma,
        lmbda=a.lmbda,
        clip_epsilon=a.clip_epsilon,
        entropy_coeff=a.entropy_coeff,
        critic_coeff=a.critic_coeff,
        action_key=action_key,
    )
    extra = terms_from_config(cfg.loss.extra_terms, {"actor": actor, "critic": critic, "loss": base})
    loss = ComposedLoss(base, cfg.loss.weights, extra)
    optim = Optimisers.for_loss(loss, {}, lr=a.lr, max_grad_norm=a.max_grad_norm)  # one Adam
    return actor, base, extra, loss, optim


def main(cfg: DictConfig) -> dict:
    a = cfg.algo
    common.setup_torch(cfg)

    # 1-2. networks, loss and optimiser
    actor, base, extra, loss, optim = networks_and_loss(cfg)

    counters = common.start_or_resume(cfg, lr=a.lr, loss=loss, optim=optim)

    def checkpoint_state() -> dict:  # what each checkpoint holds
        return {"loss": loss.state_dict(), "optim": optim.state_dict(), "networks": {"actor": actor.state_dict()}}

    # 3. on-policy collection with the current actor
    collector = make_collector(cfg, common.worker_envs(cfg), collection_policy(actor), counters)
    run = common.start_run(cfg, counters.frames)
    metrics = {}
    try:
        for batch in common.batches(collector, run, counters, checkpoint_state):
            lr = common.anneal_lr(cfg, optim, counters)
            common.count_batch(counters, batch)  # frames, iterations, episodes ended

            # 4. advantages with GAE, per ego; normalised over the egos that were live
            with torch.no_grad():
                base.value_estimator(
                    batch, params=base.critic_network_params, target_params=base.target_critic_network_params
                )
            if a.normalize_advantage:
                adv, live = batch.get(ADVANTAGE), batch.get(common.MASK).unsqueeze(-1)
                if live.sum() > 1:
                    batch.set(ADVANTAGE, (adv - adv[live].mean()) / (adv[live].std() + 1e-8) * live)

            # 5. a few epochs of minibatch updates on this batch
            data = batch.reshape(-1)
            if not extra:  # PPO's terms read only this step's entries: lighter minibatches
                data = data.exclude("next", "collector")
            for _ in range(a.epochs):
                for idx in torch.randperm(data.numel()).split(a.minibatch_size):
                    out = loss(data[idx])
                    optim.step(loss.total(out))
                    counters.updates += 1
            collector.update_policy_weights_()

            # 6. log and checkpoint
            metrics = {
                **common.episode_metrics(batch),
                **{k: float(v.detach()) for k, v in out.items() if k.startswith("loss")},
                **lr,
            }
            run.log(metrics, counters)
            if common.end_iteration(run, cfg, counters, checkpoint_state):
                break
    finally:
        collector.shutdown()
        run.close()
    return {"run_dir": str(run.dir), "counters": counters, **metrics}


if __name__ == "__main__":
    from .cli import train

    sys.exit(train(sys.argv[1:], algo="ppo"))
