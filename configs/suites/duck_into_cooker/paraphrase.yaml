# Instruction paraphrases: each episode gets one of the task's paraphrases instead of its
# canonical instruction.
instruction_mode: paraphrase
