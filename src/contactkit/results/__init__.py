"""The code behind docs/results: the protocol's arithmetic (:mod:`.protocol`: seed figures, bars, orderings),
paired bootstrap intervals, reading what ``train select`` and the
evaluations left in run folders, the experiment plans, and writing the pages from their templates.

One module per results page writer (``python -m contactkit.results.<name>``; ``scripts/`` keeps a thin
entry of each): :mod:`.ndcf`, :mod:`.ndcf_heldout`, :mod:`.ndcf_mirror`, :mod:`.ndcf_dev`,
:mod:`.ndcf_patch_analysis`, :mod:`.contact_dynamics` and the contact-dynamics checks
:mod:`.contact_dynamics_offsets`, :mod:`.contact_dynamics_vs_truth`, :mod:`.contact_dynamics_closed_loop`,
:mod:`.deformable_rigid` and :mod:`.tacgraph` (chapter VI part 2: TacGraph against ICP, Tables 6.1–6.4).
"""
