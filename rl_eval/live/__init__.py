"""Live coaching: speak to a learning agent while it trains (``nli live``).

source (microphone / WAV in real time) -> streaming endpointing (Silero VAD) -> speech-to-text
(short-window Whisper by default) -> interpreter -> :class:`rl_eval.commands.InstructionQueue` ->
:class:`rl_eval.wrappers.InstructionWrapper`; every instruction stamped at each stage, a live log and a p50/p95 latency report.
The listener (source -> endpointing -> speech-to-text -> interpreter) is :class:`corpus.speech.listener.LiveListener`;
this package wires it and the keyboard to the queue and the env. Nothing heavy is imported here.
"""
