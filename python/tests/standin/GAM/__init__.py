"""A stand-in of the released GAM package for gam-peer's tests (not the real one).

Only the names, signatures and return shapes gam_peer.gam_release uses, as the project
reads them from upstream's interfaces: ``GAM.eval.runner.GAMRunner``,
``GAM.eval.chunker.ActionChunker``, ``GAM.perception.extractor.PatchTokenExtractor``
and the evaluation loop ``python -m GAM.eval.run``. Every entry checks its arguments
(types, dtypes, shapes) and raises on anything wrong. Behind them is a scripted policy
(``GAM._standin``), not a network: it plans a pick and place by IK from what the
detector stand-in finds under the prompts and replays it chunk by chunk.

The tests put ``tests/standin`` on ``sys.path``; nothing else imports this package.
"""
