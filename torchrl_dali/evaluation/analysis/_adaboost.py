"""AdaBoost that scores chance instead of raising when no weak learner beats chance (imported lazily: sklearn).

``AdaBoostClassifier.fit`` raises "BaseClassifier ... is worse than random" when its first stump's weighted error
is at least ``1 - 1 / n_classes``, as whenever a dimension of ``ĉ`` does not change the imagination: each
original and its counterfactual are identical twins with opposite labels. The honest answer is the class prior.

>>> import numpy as np
>>> x, y = np.zeros((8, 2)), np.array([0, 1] * 4)
>>> ChanceAdaBoostClassifier(random_state=0).fit(x, y).predict_proba(x[:2])
array([[0.5, 0.5],
       [0.5, 0.5]])
"""

from __future__ import annotations

import numpy as np
from sklearn.ensemble import AdaBoostClassifier

__all__ = ["ChanceAdaBoostClassifier"]


class ChanceAdaBoostClassifier(AdaBoostClassifier):
    """``AdaBoostClassifier`` whose fit falls back to the class prior when no stump beats chance (``chance_``)."""

    def fit(self, X, y, sample_weight=None):
        try:
            super().fit(X, y, sample_weight)
            self.chance_ = False
        except ValueError as error:
            if "worse than random" not in str(error):
                raise
            self.classes_, counts = np.unique(np.asarray(y), return_counts=True)
            self.n_classes_ = len(self.classes_)
            self.n_features_in_ = np.asarray(X).shape[1]
            self.prior_ = counts / counts.sum()
            self.chance_ = True
        return self

    def predict_proba(self, X):
        if getattr(self, "chance_", False):
            return np.tile(self.prior_, (len(X), 1))
        return super().predict_proba(X)

    def predict(self, X):
        if getattr(self, "chance_", False):
            return np.full(len(X), self.classes_[int(np.argmax(self.prior_))])
        return super().predict(X)

    def decision_function(self, X):
        if getattr(self, "chance_", False):
            return np.zeros(len(X)) if self.n_classes_ == 2 else np.zeros((len(X), self.n_classes_))
        return super().decision_function(X)
