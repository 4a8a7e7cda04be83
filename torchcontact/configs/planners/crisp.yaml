# CRISP alone, open loop (torchcontact plan): the object-level contact plan with CRISPPlanConfig's and
# CRISPConfig's defaults; `plan --planner crisp-mppi` writes the plan crisp-mppi follows, with its config.
name: crisp
crisp: {}
