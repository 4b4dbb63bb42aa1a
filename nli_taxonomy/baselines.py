"""Baselines scored in the same harness as the BERT+MLP model: TF-IDF + logistic regression, keyword rules.

* :class:`TfidfLogReg` - word 1-2-grams + character 2-5-grams, TF-IDF, multinomial logistic
  regression (scikit-learn). Saved as JSON (vocabularies, idf, coefficients), never pickled.
* :class:`KeywordMatcher` - ordered regular-expression rules from ``keyword_rules.toml`` (first
  match wins, else the fallback subtype), what a hand-written intent matcher does. The rules file
  names subtype ids; it is validated against the taxonomy, which stays the source of labels.
"""

from __future__ import annotations

import json
import re
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from nli_taxonomy.data import LabeledExamples
from nli_taxonomy.taxonomy import Taxonomy, TaxonomyError

DEFAULT_RULES_PATH = Path(__file__).with_name("keyword_rules.toml")


class TfidfLogReg:
    """TF-IDF features + logistic regression over the taxonomy's subtypes."""

    def __init__(self, label_names: Sequence[str], C: float = 10.0, seed: int = 0) -> None:
        self.label_names = list(label_names)
        self.C = C
        self.seed = seed
        self._word = None
        self._char = None
        self._lr = None

    @staticmethod
    def _vectorizers():
        from sklearn.feature_extraction.text import TfidfVectorizer

        word = TfidfVectorizer(
            analyzer="word", ngram_range=(1, 2), sublinear_tf=True, lowercase=True, token_pattern=r"(?u)\b\w+\b"
        )
        char = TfidfVectorizer(analyzer="char_wb", ngram_range=(2, 5), sublinear_tf=True, lowercase=True, min_df=2)
        return word, char

    def _features(self, texts: Sequence[str]):
        from scipy.sparse import hstack

        return hstack([self._word.transform(texts), self._char.transform(texts)]).tocsr()

    def fit(self, examples: LabeledExamples, taxonomy: Taxonomy) -> "TfidfLogReg":
        from sklearn.linear_model import LogisticRegression

        self._word, self._char = self._vectorizers()
        self._word.fit(examples.texts)
        self._char.fit(examples.texts)
        self._lr = LogisticRegression(C=self.C, max_iter=2000, class_weight="balanced", random_state=self.seed)
        self._lr.fit(self._features(examples.texts), examples.label_indices(taxonomy))
        return self

    def predict_proba(self, texts: Sequence[str]) -> np.ndarray:
        if self._lr is None:
            raise RuntimeError("TfidfLogReg: call fit() or from_json() first")
        p = self._lr.predict_proba(self._features(list(texts)))
        out = np.zeros((len(texts), len(self.label_names)), dtype=np.float64)
        out[:, self._lr.classes_] = p  # labels unseen in training keep probability 0
        return out

    # JSON persistence: the fitted state is plain numbers and strings.
    def to_json(self) -> dict[str, Any]:
        def vec_state(v):
            return {"vocabulary": {k: int(i) for k, i in v.vocabulary_.items()}, "idf": v.idf_.tolist()}

        return {
            "kind": "tfidf_logreg",
            "label_names": self.label_names,
            "C": self.C,
            "seed": self.seed,
            "word": vec_state(self._word),
            "char": vec_state(self._char),
            "classes": self._lr.classes_.tolist(),
            "coef": self._lr.coef_.tolist(),
            "intercept": self._lr.intercept_.tolist(),
        }

    def save(self, path: str | Path) -> None:
        Path(path).write_text(json.dumps(self.to_json()), encoding="utf-8")

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> "TfidfLogReg":
        from sklearn.linear_model import LogisticRegression

        if d.get("kind") != "tfidf_logreg":
            raise ValueError(f"not a TF-IDF + logistic regression baseline (kind={d.get('kind')!r})")
        m = cls(d["label_names"], d["C"], d["seed"])
        m._word, m._char = cls._vectorizers()
        for v, state in ((m._word, d["word"]), (m._char, d["char"])):
            v.vocabulary_ = state["vocabulary"]
            v.idf_ = np.asarray(state["idf"], dtype=np.float64)
        lr = LogisticRegression()
        lr.classes_ = np.asarray(d["classes"])
        lr.coef_ = np.asarray(d["coef"], dtype=np.float64)
        lr.intercept_ = np.asarray(d["intercept"], dtype=np.float64)
        m._lr = lr
        return m

    @classmethod
    def load(cls, path: str | Path) -> "TfidfLogReg":
        try:
            return cls.from_json(json.loads(Path(path).read_text(encoding="utf-8")))
        except (json.JSONDecodeError, KeyError, ValueError) as e:
            raise ValueError(f"{path}: not a saved TF-IDF baseline ({e})") from None


@dataclass(frozen=True)
class KeywordRule:
    subtype: str
    patterns: tuple[re.Pattern, ...]


class KeywordMatcher:
    """Ordered keyword rules: the first rule with a matching pattern names the subtype."""

    def __init__(self, rules: Sequence[KeywordRule], fallback: str, label_names: Sequence[str]) -> None:
        self.rules = list(rules)
        self.fallback = fallback
        self.label_names = list(label_names)

    @classmethod
    def from_file(cls, taxonomy: Taxonomy, path: str | Path | None = None) -> "KeywordMatcher":
        p = Path(path) if path else DEFAULT_RULES_PATH
        try:
            data = tomllib.loads(p.read_text(encoding="utf-8"))
        except (OSError, tomllib.TOMLDecodeError) as e:
            raise TaxonomyError(f"{p}: cannot read keyword rules ({e})") from None
        known = set(taxonomy.label_names)
        fallback = data.get("fallback")
        if fallback not in known:
            raise TaxonomyError(f"{p}: fallback {fallback!r} is not a taxonomy subtype")
        rules = []
        for i, r in enumerate(data.get("rules", [])):
            sub = r.get("subtype")
            if sub not in known:
                raise TaxonomyError(f"{p}: rules[{i}].subtype {sub!r} is not a taxonomy subtype")
            try:
                pats = tuple(re.compile(x, re.IGNORECASE) for x in r.get("patterns", []))
            except re.error as e:
                raise TaxonomyError(f"{p}: rules[{i}] ({sub}): bad regular expression: {e}") from None
            rules.append(KeywordRule(sub, pats))
        return cls(rules, fallback, taxonomy.label_names)

    def predict_one(self, text: str) -> str:
        for rule in self.rules:
            if any(p.search(text) for p in rule.patterns):
                return rule.subtype
        return self.fallback

    def predict_proba(self, texts: Sequence[str]) -> np.ndarray:
        pos = {n: i for i, n in enumerate(self.label_names)}
        out = np.zeros((len(texts), len(self.label_names)))
        for r, t in enumerate(texts):
            out[r, pos[self.predict_one(t)]] = 1.0
        return out
