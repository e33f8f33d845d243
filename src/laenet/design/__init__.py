"""LLM-augmented reward design (LLaRA, paper §V-B, Algorithm 2), in three layers:

* :mod:`laenet.design.sandbox`: where model-written code runs, isolated, and the checks of a candidate;
* :mod:`laenet.design.designers`: who proposes candidates (a language model, the evolutionary baseline);
* the loop itself: :mod:`laenet.design.loop` (Algorithm 2) with its settings (:mod:`~laenet.design.config`,
  without torch: the command line's defaults), its :mod:`~laenet.design.journal`, the scoring
  of candidates (:mod:`~laenet.design.evaluation`), the one-go rounds of structured answers
  (:mod:`~laenet.design.round_training`) and the reference flights (:mod:`~laenet.design.reference`).
"""
