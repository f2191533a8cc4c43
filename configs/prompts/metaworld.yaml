# The paper's "Meta-World Prompt Template" (appendix, Figure "The single stage prompt template ...
# used for Meta-World"), word for word. Used for the Meta-World tasks when labeler.prompt_template=auto.
#
# Placeholders: {goal} is replaced by the task's goal description (appendix goal table, e.g.
# "Press a button."); {image1} and {image2} mark where Image 1 and Image 2 go (each exactly
# once, Image 1 first). Any other text, braces included, is sent as it is.
# Note: the paper's template puts ". " after the goal and its goals end in ".", so the filled
# prompt reads "The goal is: Press a button.. What is ..." — kept, as in the paper.
name: metaworld
system: null
user: |-
  Consider the following two images:
  Image 1:
  {image1}

  Image 2:
  {image2}

  1. Describe the common elements in both images.
  2. The goal is: {goal}. What is the difference between Image 1 and Image 2 in terms of achieving the goal?
  3. Is the goal better achieved in Image 1 or Image 2? Answer this question with 0 if the goal is better achieved in Image 1, with 1 if it is better achieved in Image 2, and with -1 if there is no difference. Conclude with 'the answer is' followed by the final solution.
