"""nli-coach, the application: the ``nli`` command line and the whole-toolkit demo (``make demo``).

The top floor of the toolkit: it composes the parts, each of which imports only the floors below it::

    nli_taxonomy (taxonomy, classifier, shared file helpers)  <-  corpus  <-  annotation  <-  rl_eval  <-  nli_coach

``tests/test_layering.py`` checks that no module imports a floor above its own.
"""

__version__ = "0.1.0"
