"""The adversary's front half: who the risky agent is, what it should do, its rule-based future
``T_base`` and the scene sent to the editor."""
