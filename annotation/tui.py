"""Terminal mode (``nli annotate DATASET --tui``): text-only labeling in a plain prompt loop, for SSH.

Same keys as the web app (the taxonomy's one keymap, :mod:`nli_taxonomy.keymap`), same store, same validation. Each answer
is committed before the next prompt, so closing the terminal loses nothing.
"""

from __future__ import annotations

from typing import Callable

from annotation.session import AnnotationSession, ConflictError, Order
from annotation.shortcuts import command_keys, label_shortcuts
from nli_taxonomy.keymap import Keymap
from annotation.store import StoreError


def _legend(session: AnnotationSession) -> str:
    keys = label_shortcuts(session.taxonomy)
    lines = ["Labels (type one or more keys or ids, e.g. '1 e' for an action plus Causal):"]
    for t in session.taxonomy.types:
        lines.append(f"  {t.name:<10} " + "  ".join(f"[{keys[s.id]}] {s.name}" for s in t.subtypes))
    key = Keymap.of(session.taxonomy).command_key
    lines.append(
        f"Other: [{key('accept model suggestion')}] accept model suggestion  [{key('skip')}] skip  [{key('undo')}] undo  "
        f"[{key('note')} TEXT] note  [{key('edit transcript')} TEXT] fix transcript  "
        f"[Enter] next  [{key('back')}] back  [{key('help')}] help  [{key('quit')}] quit"
    )
    return "\n".join(lines)


def run_tui(
    session: AnnotationSession,
    annotator: str,
    order: Order = Order.dataset,
    *,
    input_fn: Callable[[str], str] = input,
    print_fn: Callable[[str], None] = print,
) -> dict[str, int]:
    """Label until the queue is done or the user quits; returns the annotator's progress."""
    keys = label_shortcuts(session.taxonomy)
    by_key = {k: lab for lab, k in keys.items()}
    commands = command_keys(session.taxonomy)
    key = Keymap.of(session.taxonomy).command_key
    names = {s.id: s.name for s in session.taxonomy.subtypes}
    q = session.queue(annotator, order)
    ids = [r["item_id"] for r in q["items"]]
    pos = ids.index(q["resume"])
    print_fn(_legend(session))
    print_fn(
        f"annotator {annotator}: {q['progress']['labeled']} labeled, {q['progress']['remaining']} to go; model: {session.suggestions.status}"
    )
    while 0 <= pos < len(ids):
        view = session.item_view(ids[pos], annotator)
        sug = view["suggestion"]
        mine = view["mine"]
        print_fn("")
        print_fn(f"[{pos + 1}/{len(ids)}] {view['item_id']}  {view['session_id']} {view['training_level']}".rstrip())
        print_fn(
            f"  \u201c{view['text']}\u201d"
            + (f"   (STT: \u201c{view['original_text']}\u201d)" if view["transcript_version"] else "")
        )
        if sug and sug["labels"]:
            conf = "" if sug["confidence"] is None else f" {100 * sug['confidence']:.0f}%"
            print_fn(f"  model: {' + '.join(names.get(x, x) for x in sug['labels'])}{conf}")
        if mine:
            print_fn(f"  yours: {mine['status']} {' + '.join(names.get(x, x) for x in mine['labels'])}".rstrip())
        try:
            answer = input_fn("> ").strip()
        except (EOFError, KeyboardInterrupt):
            print_fn("")
            break
        cmd, _, rest = answer.partition(" ")
        try:
            if answer == "":
                pos += 1
            elif answer in (key("quit"), "quit", "exit"):
                break
            elif answer in (key("help"), "help"):
                print_fn(_legend(session))
            elif answer == key("back"):
                pos = max(0, pos - 1)
            elif answer == key("skip"):
                session.skip(view["item_id"], annotator, source="tui")
                pos += 1
            elif answer == key("undo"):
                ev = session.undo(annotator, source="tui")
                if ev is None:
                    print_fn("  nothing to undo")
                else:
                    print_fn("  undone")
                    pos = ids.index(ev.item_id) if ev.item_id in ids else pos
            elif answer == key("accept model suggestion"):
                if not (sug and sug["labels"]):
                    print_fn("  no model suggestion for this item")
                else:
                    session.label(view["item_id"], annotator, sug["labels"], source="tui")
                    pos += 1
            elif cmd == key("note") and rest:
                labels = mine["labels"] if mine and mine["status"] == "labeled" else None
                if labels:
                    session.label(view["item_id"], annotator, labels, note=rest, source="tui")
                else:
                    session.skip(view["item_id"], annotator, note=rest, source="tui")
                print_fn("  note saved")
            elif cmd == key("edit transcript") and rest:
                session.edit_transcript(
                    view["item_id"], annotator, rest, base_version=view["transcript_version"], source="tui"
                )
                print_fn("  transcript saved (original kept)")
            else:
                tokens = [x for x in answer.replace(",", " ").split() if x]
                labels = [by_key.get(x, x) for x in tokens]
                bad = [x for x in tokens if x in commands]
                if bad:
                    raise ValueError(f"{bad[0]!r} is a command key, not a label; type '?' for help")
                session.label(view["item_id"], annotator, labels, source="tui")
                pos += 1
        except (ValueError, StoreError, ConflictError) as e:
            print_fn(f"  ! {e}")
    p = session.progress(annotator)
    print_fn(f"annotator {annotator}: {p['labeled']} labeled, {p['skipped']} skipped, {p['remaining']} to go")
    return {k: p[k] for k in ("labeled", "skipped", "remaining", "total")}
