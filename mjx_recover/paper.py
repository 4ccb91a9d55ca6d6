"""The paper's numbers: "The Automated Fault-Recovery for Four-Legged
Robots using Parallel Genetic Algorithm", IES 2013. Its Table 1 settings are
:class:`mjx_recover.config.Config`'s defaults; its results, to compare against, are here.
"""

# Table 1.
POPULATION = 50
GENERATIONS = 300
CROSSOVER_RATE = 0.9
MUTATION_RATE = 0.05
RUNS = 5  # "# of experiments": recovery runs per broken joint
SAMPLES = 100  # trajectory points the recovery fitness compares (section 3.3)

# Table 2: its joint -> (average distance, its std, performance recovery ratio).
# Its joints 1-4 are lower and 5-8 upper joints (SEGMENTS): the table's header says
# the opposite, but the text ("upper joint failure (40%~57% recovered) ... lower joint
# disconnection (55%~70% recovered)"; "When the lower joint 1~4 are broken, joint 3 (61.6 %)
# ... joint 1 (69.2%)"), the numbers and Fig. 7 agree with each other, not with the header.
# A robot's description pairs its joints with these (JointSpec.paper_joint).
SEGMENTS = {1: "lower", 2: "lower", 3: "lower", 4: "lower",
            5: "upper", 6: "upper", 7: "upper", 8: "upper"}
TABLE2 = {
    1: (29.388, 3.272, 0.692), 2: (30.722, 5.425, 0.723), 3: (26.182, 2.088, 0.616),
    4: (23.477, 4.133, 0.552), 5: (17.724, 2.086, 0.417), 6: (23.805, 4.388, 0.560),
    7: (24.475, 2.929, 0.576), 8: (17.375, 4.220, 0.409),
}
INTACT_DISTANCE = 42.441  # Fig. 4a: the intact gait's distance along +X (the simulator's units)
