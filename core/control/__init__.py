"""The augmented-dexterity controller: the state machine, the five subtasks and the ports it drives."""
