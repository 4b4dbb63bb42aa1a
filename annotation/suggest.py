"""Model pre-annotation: the current classifier's suggestion and confidence for each utterance.

The classifier is ``nli_taxonomy.interpreter.Interpreter`` (``--model DIR``, default: the model
shipped with nli-coach). When it cannot be loaded, annotation goes on without suggestions and
the app says why, instead of failing.
"""

from __future__ import annotations

import logging
import threading
from typing import Protocol, Sequence

from annotation.store import AnnotationStore, Suggestion

log = logging.getLogger("annotation")


class Suggester(Protocol):
    """Anything that labels texts: ``name`` identifies the model in the log and in reports."""

    name: str

    def suggest(self, texts: Sequence[str]) -> list[Suggestion]: ...


class InterpreterSuggester:
    """Suggestions from ``Interpreter.from_pretrained(model_dir)``."""

    def __init__(self, model_dir: str | None = None, batch_size: int = 32) -> None:
        from nli_taxonomy.interpreter import Interpreter  # heavy (torch): only when suggestions are wanted

        self._interp = Interpreter.from_pretrained(model_dir)
        self.name = f"interpreter:{model_dir or 'default'}"
        self.batch_size = batch_size

    def suggest(self, texts: Sequence[str]) -> list[Suggestion]:
        out: list[Suggestion] = []
        for i in range(0, len(texts), self.batch_size):
            for ins in self._interp.interpret_batch(list(texts[i : i + self.batch_size])):
                labels = tuple(getattr(ins, "labels", None) or ((ins.subtype,) if ins.subtype else ()))
                out.append(Suggestion(ins.subtype, labels, ins.confidence, self.name))
        return out


class SuggestionService:
    """Computes suggestions for all items once (in a background thread) and caches them in the store.

    ``status`` is what the UI shows: ``"off"``, ``"loading"``, ``"ready"`` or ``"unavailable: <why>"``.
    """

    def __init__(
        self, store: AnnotationStore, items: Sequence[tuple[str, str]], factory=None, *, enabled: bool = True
    ) -> None:
        self._store = store
        self._items = list(items)
        self._factory = factory
        self._lock = threading.Lock()
        self._by_item: dict[str, Suggestion] = {}
        self._texts: dict[str, str] = {}
        self.model: Suggester | None = None
        self.status = "loading" if enabled else "off: started with --no-model"
        self._enabled = enabled

    def start(self, background: bool = True) -> None:
        if not self._enabled:
            return
        if background:
            threading.Thread(target=self._run, name="suggestions", daemon=True).start()
        else:
            self._run()

    def _run(self) -> None:
        try:
            self.model = (self._factory or InterpreterSuggester)()
        except Exception as e:  # missing package, missing model dir, corrupt weights: annotate without
            self.status = f"unavailable: {type(e).__name__}: {e}"
            log.warning("model suggestions are off: %s", self.status)
            return
        try:
            self._compute([(i, t) for i, t in self._items])
            self.status = "ready"
        except Exception as e:
            self.status = f"unavailable: {type(e).__name__}: {e}"
            log.warning("model suggestions failed: %s", self.status)

    def _compute(self, items: list[tuple[str, str]]) -> None:
        assert self.model is not None
        cached = self._store.get_suggestions(self.model.name)
        todo = [(i, t) for i, t in items if (i, t) not in cached]
        if todo:
            if len(todo) > 1:
                log.info(
                    "computing %s suggestions for %d utterances (cached for next time)", self.model.name, len(todo)
                )
            new = self.model.suggest([t for _, t in todo])
            if len(new) != len(todo):
                raise RuntimeError(f"model returned {len(new)} suggestions for {len(todo)} texts")
            self._store.put_suggestions([(i, t, s) for (i, t), s in zip(todo, new)])
            cached.update({(i, t): s for (i, t), s in zip(todo, new)})
        with self._lock:
            for i, t in items:
                self._by_item[i] = cached[(i, t)]
                self._texts[i] = t

    def get(self, item_id: str, text: str) -> Suggestion | None:
        """The suggestion for the item's *current* transcript (recomputed after an edit)."""
        with self._lock:
            s = self._by_item.get(item_id)
            if s is not None and self._texts.get(item_id) == text:
                return s
        if self.model is None or self.status != "ready":
            return None
        try:
            self._compute([(item_id, text)])
        except Exception as e:
            log.warning("suggestion for %s failed: %s", item_id, e)
            return None
        with self._lock:
            return self._by_item.get(item_id)

    def confidence(self, item_id: str) -> float | None:
        with self._lock:
            s = self._by_item.get(item_id)
        return None if s is None else s.confidence
