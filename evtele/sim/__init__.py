"""Plant, noise schedule, tasks and episodes: where everything is assembled."""

from evtele.sim.plant import Plant
from evtele.sim.task import NoiseWindow, Task, default_task, find_tasks, load_task

__all__ = ["Plant", "Task", "NoiseWindow", "load_task", "default_task", "find_tasks"]
