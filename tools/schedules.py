"""The like-for-like runs' schedule lengths (tools/train_recipe2.py), in a module of their own so that the tools
that only read committed scores (refine_promotion, schedule_verdict) need not import the training driver."""
STEPS = 30000  # the long runs' schedule
# runs whose OneCycle schedule is not STEPS long; such a run trains only beside runs of the same schedule
SCHEDULES = {"ivf_40k": 40000}
