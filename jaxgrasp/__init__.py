"""jaxgrasp: batched, jit-compiled regrasp planning for multi-fingered hands.

Load a hand (`load_hand`), an object (`make_object` / `load_mesh_object`), build a
`GraspProblem` (`make_problem`), score populations (`evaluate`), synthesise grasps with the
paper's GA (`synthesize`, `synthesize_many`), plan manipulation tasks with regrasps and
finger gaiting (`plan`; many at once: `plan_many`) and run resumable parameter sweeps
(`jaxgrasp.sweep.sweep`).
"""

__version__ = "0.1.0"

from jaxgrasp.errors import HandModelError, JaxgraspError, ParameterError, ShapeError
from jaxgrasp.fitness import REASONS, Evaluation, evaluate, evaluate_batch, reason_names
from jaxgrasp.ga import GAConfig, GAResult, evolve, evolve_many, run_keys
from jaxgrasp.gaiting import PlannerConfig, plan, plan_many, rotation_task, translation_task
from jaxgrasp.hand import FingerOverride, Hand, hand_summary, load_hand
from jaxgrasp.ik import IKResult, finger_ik, hand_ik
from jaxgrasp.memetic import MemeticConfig, MemeticSynthesis, synthesize_memetic
from jaxgrasp.objects import GraspObject, load_mesh_object, make_object, object_summary
from jaxgrasp.plan import Plan, Rotate, Step, Task, Translate
from jaxgrasp.problem import WEIGHT_PRESETS, GraspProblem, make_problem
from jaxgrasp.sharding import batch_mesh, chunked, sharded_map
from jaxgrasp.synthesis import Synthesis, stack_problems, synthesize, synthesize_many

__all__ = [
    "REASONS",
    "WEIGHT_PRESETS",
    "Evaluation",
    "FingerOverride",
    "GAConfig",
    "GAResult",
    "GraspObject",
    "GraspProblem",
    "Hand",
    "HandModelError",
    "IKResult",
    "JaxgraspError",
    "MemeticConfig",
    "MemeticSynthesis",
    "ParameterError",
    "Plan",
    "PlannerConfig",
    "Rotate",
    "ShapeError",
    "Step",
    "Synthesis",
    "Task",
    "Translate",
    "__version__",
    "batch_mesh",
    "chunked",
    "evaluate",
    "evaluate_batch",
    "evolve",
    "evolve_many",
    "finger_ik",
    "hand_ik",
    "hand_summary",
    "load_hand",
    "load_mesh_object",
    "make_object",
    "make_problem",
    "object_summary",
    "plan",
    "plan_many",
    "reason_names",
    "rotation_task",
    "run_keys",
    "sharded_map",
    "stack_problems",
    "synthesize",
    "synthesize_many",
    "synthesize_memetic",
    "translation_task",
]
