"""The flat agent (DreamerAgent) and `make_agent`, which builds the agent a config names.

DreamerAgent = WorldModel + FlatActorCritic + one Adam optimiser each (world model, actor,
critic) with the config's learning rates, eps and gradient clipping. bf16 precision runs the
forward passes under torch.autocast(bfloat16); losses, recurrent states and optimiser maths
stay fp32.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import torch

from s2hwm.agents.base import Agent, adam, compile_networks, imagination_starts
from s2hwm.agents.flat import FlatActorCritic
from s2hwm.agents.hierarchy import HierarchicalAgent
from s2hwm.agents.returns import replay_value_loss
from s2hwm.config import Config
from s2hwm.nets.layers import eval_mode


def make_agent(cfg: Config, obs_space: gym.Space, act_space: gym.Space) -> Agent:
    """The hierarchical S2-HWM agent if `hierarchy.enabled`, else the flat DreamerV3 agent."""
    if cfg.hierarchy.enabled:
        return HierarchicalAgent(cfg, obs_space, act_space)
    return DreamerAgent(cfg, obs_space, act_space)


class DreamerAgent(Agent):
    def __init__(self, cfg: Config, obs_space: gym.Space, act_space: gym.Space):
        super().__init__(cfg, obs_space, act_space)
        self.ac = FlatActorCritic(
            cfg.actor_critic, cfg.world_model, self.wm.feat_size, self.action_size, self.discrete
        )
        self.to(self.device)
        wm, ac = cfg.world_model, cfg.actor_critic
        self.optimizers = {
            "wm": adam(self.wm.parameters(), wm.lr, wm.eps),
            "actor": adam(self.ac.actor.parameters(), ac.actor_lr, ac.eps),
            "critic": adam(self.ac.critic.parameters(), ac.critic_lr, ac.eps),
        }
        if cfg.train.compile:
            compile_networks(self)

    # ------------------------------------------------------------ acting

    def initial_state(self, batch_size: int) -> dict:
        return {
            "latent": self.wm.initial(batch_size),
            "action": torch.zeros(batch_size, self.action_size, device=self.device),
        }

    @torch.no_grad()
    def policy(
        self, obs: np.ndarray, is_first: np.ndarray, state: dict | None, mode: str = "train"
    ):
        """One posterior step and an action. obs [B, ...], is_first [B] bool.

        -> action (np [B] int64 or [B, A] float32 in the space's bounds), new state,
        extras (np arrays [B, ...]: `gate` and `rho` with context).
        """
        if mode not in ("train", "eval"):
            raise ValueError(f"mode must be 'train' or 'eval', got {mode!r}")
        obs_t, first = self.obs_to_device(obs, is_first)
        if state is None:
            state = self.initial_state(obs_t.shape[0])
        sample = mode == "train"
        sample_z = sample or self.cfg.train.eval_posterior == "sample"
        with eval_mode(self), self.autocast():  # no gate noise while acting
            embed = self.wm.embed(obs_t)
            latent = self.wm.obs_step(state["latent"], state["action"], embed, first, sample_z)
            action = self.ac.actor.act(self.wm.feat(latent), sample=sample).float()
        extras = {}
        if "gate" in latent:
            extras["gate"] = latent["gate"].float().cpu().numpy()
            extras["rho"] = latent["rho"].float().cpu().numpy()
        return self.env_action(action), {"latent": latent, "action": action}, extras

    # ------------------------------------------------------------ training

    def train_step(self, batch: dict) -> dict[str, float]:
        """One world-model update and one actor-critic update. batch: arrays [B, T, ...]."""
        self.train()
        batch = self.to_device(batch)
        wm_cfg, ac_cfg = self.cfg.world_model, self.cfg.actor_critic
        with self.autocast():
            post, _, metrics, wm_loss = self.wm.loss(batch)
        metrics["wm/grad_norm"] = self.optimize(
            "wm", wm_loss, list(self.wm.parameters()), wm_cfg.grad_clip
        )

        demo = None if ac_cfg.demo_starts else batch.get("demo")
        start, start_cont, index = imagination_starts(
            post, batch["is_terminal"], ac_cfg.imag_starts, demo
        )
        with self.autocast():
            actor_loss, critic_loss, ac_metrics, traj = self.ac.loss(self.wm, start, start_cont)
            if ac_cfg.repval > 0:
                rep_loss, rep_ret = replay_value_loss(
                    self.ac.critic,
                    self.ac.slow_critic,
                    self.wm.feat(post),
                    batch,
                    index,
                    traj["return"][0],
                    ac_cfg.gamma,
                    ac_cfg.lam,
                    ac_cfg.slow_critic_reg,
                )
                critic_loss = critic_loss + ac_cfg.repval * rep_loss
                ac_metrics["critic/loss"] = critic_loss.detach().float()
                ac_metrics["critic/replay_loss"] = rep_loss.detach().float()
                ac_metrics["critic/replay_return"] = rep_ret
        metrics.update(ac_metrics)
        actor_params = list(self.ac.actor.parameters())
        critic_params = list(self.ac.critic.parameters())
        # Dynamics backprop: the actor's loss also reaches the world model and the critic,
        # whose own updates are done; only the actor's parameters take its gradient.
        metrics["actor/grad_norm"] = self.optimize(
            "actor", actor_loss, actor_params, ac_cfg.grad_clip, inputs=actor_params
        )
        metrics["critic/grad_norm"] = self.optimize(
            "critic", critic_loss, critic_params, ac_cfg.grad_clip, inputs=critic_params
        )
        self.ac.update_slow_critic()
        return self.finish(metrics)
