"""Classical controllers over the four actions: ``rule_based`` and ``mpc`` (the floors a learned
policy must beat) and the privileged ``tracker`` (the ceiling). Each is built from what it
needs (the observation layout, the vessel model, the control interval), and a privileged one
from a ``Truth`` accessor; ``from_env(env)`` builds any of them for a ``VesselAvoidEnv``."""
