"""SAC for every ego: continuous actions (TanhNormal actor, Q(o, a)) or lane actions
(discrete SAC, Q(o, .)); twin Q networks, learned temperature alpha, soft target updates.

    python -m marl_drive.train.sac env.action=continuous scenario=merge collector.total_frames=100000
"""

from __future__ import annotations

import sys

from omegaconf import DictConfig

from ..collectors import make_collector
from ..losses import ComposedLoss, LossNetwork, n_step_returns, sac_loss, target_updater, terms_from_config, use_n_step
from ..models import actor_action_key, collection_policy, q_network, stochastic_actor
from ..models.policies import ACTION, action_spec
from . import common
from .updates import Optimisers, replay_updates

SAC_PARTS = {"actor": "actor_network_params", "critic": "qvalue_network_params", "alpha": "log_alpha"}


def term_modules(actor, base) -> dict:
    """What user loss terms get as `modules`: the actor (SACLoss trains that module's own parameters),
    `qnet` the critic as the loss trains it (its first Q twin: SACLoss trains re-sampled
    copies, `base.qvalue_network_params`, not the module it was given) and the loss itself."""
    return {"actor": actor, "qnet": LossNetwork(base, "qvalue_network", index=0), "loss": base}


def networks_and_loss(cfg: DictConfig):
    """Steps 1 and 2 of `main`: the actor and twin Q for the env's specs, SAC's loss with the
    config's weights and extra terms -> (actor, base loss, composed loss, the key of the
    actor's draws)."""
    a = cfg.algo
    # 1. environment specs (no SUMO yet) -> actor pi(a|o) and a Q network per ego
    env = common.spec_env(cfg)
    model = common.model_config(cfg, centralised_critic=a.centralised_critic)
    actor, qnet = stochastic_actor(env, model), q_network(env, model)
    spec, action_key = action_spec(env), actor_action_key(env, model)
    env.close()

    # 2. loss: SAC (twin Q, learned alpha) + user terms; finished egos masked
    base = sac_loss(
        actor,
        qnet,
        spec,
        gamma=a.gamma,
        alpha_init=a.alpha_init,
        target_entropy=a.target_entropy,
        action_key=action_key,
    )
    extra = terms_from_config(cfg.loss.extra_terms, term_modules(actor, base))
    loss = ComposedLoss(base, cfg.loss.weights, extra)
    use_n_step(base, a.n_steps)
    return actor, base, loss, action_key


def main(cfg: DictConfig) -> dict:
    a = cfg.algo
    common.setup_torch(cfg)
    actor, base, loss, action_key = networks_and_loss(cfg)
    target = target_updater(base, "soft", tau=a.tau)
    # actor, critic and temperature: an optimiser each, each clipped on its own
    alpha_lr = {} if a.alpha_lr is None else {"alpha": a.alpha_lr}
    optim = Optimisers.for_loss(loss, SAC_PARTS, lr=a.lr, max_grad_norm=a.max_grad_norm, part_lrs=alpha_lr)
    buffer = common.replay_buffer(cfg, a.buffer_size, a.batch_size)  # with the learner, or on Ray

    counters = common.start_or_resume(cfg, lr=a.lr, loss=loss, optim=optim, buffer=buffer)

    def checkpoint_state() -> dict:  # what each checkpoint holds
        return {
            "loss": loss.state_dict(),
            "optim": optim.state_dict(),
            "buffer": buffer.state_dict(),
            "networks": {"actor": actor.state_dict()},
        }

    # 3. collection: random actions for the warm-up, then the stochastic actor. An actor with a
    # box of its own is its own warm-up: its untrained draws spread over that box, which the
    # collector's random actions (drawn in the env's box, with no draw of the actor) would not
    random_frames = a.warmup_frames if action_key == ACTION else 0
    collector = make_collector(
        cfg, common.worker_envs(cfg), collection_policy(actor), counters, init_random_frames=random_frames
    )
    run = common.start_run(cfg, counters.frames)
    metrics = {}
    try:
        for batch in common.batches(collector, run, counters, checkpoint_state):
            lr = common.anneal_lr(cfg, optim, counters)
            common.count_batch(counters, batch)  # frames, iterations, episodes ended
            buffer.extend(n_step_returns(batch, a.n_steps, a.gamma).reshape(-1).exclude("collector"))

            # 4. updates from replayed transitions: critic, actor and alpha in one backward pass
            losses = {}
            if counters.frames >= a.warmup_frames:
                out = replay_updates(loss, optim, buffer, target, a.updates_per_batch, counters)
                losses = {k: float(v.detach()) for k, v in out.items() if k.startswith("loss")}
                losses["alpha"] = float(out.get("alpha"))
            collector.update_policy_weights_()

            # 5. log and checkpoint
            metrics = {**common.episode_metrics(batch), **losses, **lr}
            run.log(metrics, counters)
            if common.end_iteration(run, cfg, counters, checkpoint_state):
                break
    finally:
        collector.shutdown()
        run.close()
    return {"run_dir": str(run.dir), "counters": counters, **metrics}


if __name__ == "__main__":
    from .cli import train

    sys.exit(train(sys.argv[1:], algo="sac"))
