"""The learned abstraction: (side view, abstract state) pairs, a classifier, its evaluation."""
