"""A simulated precision benchmark: 2-D peg insertion tasks, scripted pt/pm/tm
demonstrators, and closed-loop evaluation (numpy, vectorised over episodes)."""

from .evaluate import Evaluation, evaluate, policy_mismatch, policy_sampler
from .experts import PmKnobs, demonstrations, expert_targets
from .generate import write_demonstrations
from .tasks import CONTEXT_NAMES, FULL, NARROW, TASKS, Conditions, Envs, Task, get_task

__all__ = ["CONTEXT_NAMES", "Conditions", "Envs", "Evaluation", "FULL", "NARROW", "PmKnobs", "TASKS", "Task",
           "demonstrations", "evaluate", "expert_targets", "get_task", "policy_mismatch", "policy_sampler",
           "write_demonstrations"]
