"""The augmented-dexterity controller: state machine, subtasks, trial runner, supervisor."""
