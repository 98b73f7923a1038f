"""Reproduction of the thesis's section 6.1 simulation study (Figs. 6.3-6.10).

- :mod:`bench.thesis.study`: the computation (:func:`~bench.thesis.study.run_study`
  returns a :class:`~bench.thesis.study.Study` of plain numbers);
- :mod:`bench.thesis.plots`: the figures drawn from it;
- :mod:`bench.thesis.report`: the Markdown report (introduction in
  ``report_intro.md``), sections per figure;
- :mod:`bench.thesis.reference`: the thesis's own numbers.

``bench/reproduce_thesis.py`` is the command that runs all of it.
"""
