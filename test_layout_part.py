"""Tests of layout.py (LGOL): a short training on synthetic scenes beats a fixed-prior baseline, the phrase
decides what is found, layout_map is exact, augmentations stay in the image, bad inputs fail in one line, and the
Grounding DINO backend runs on a tiny random model (when transformers is installed)."""
import hashlib
import math

import pytest
import torch
import torch.nn.functional as F

import layout

_LAYOUT_COLOURS = {"red": (0.85, 0.12, 0.1), "green": (0.1, 0.7, 0.2), "blue": (0.15, 0.25, 0.9),
                   "yellow": (0.9, 0.85, 0.1)}
_LAYOUT_PHRASES = [f"{c} {s}" for c in _LAYOUT_COLOURS for s in ("cube", "can")]
_LAYOUT_VOCAB = _LAYOUT_PHRASES + ["gripper"]


def _layout_text(texts, dim=64):
    """Stand-in for ssi.text_features: hashed word vectors (the test must not depend on ssi.py)."""
    words = [t.split() for t in texts]
    L = max(len(w) for w in words)
    out, mask = torch.zeros(len(texts), L, dim), torch.zeros(len(texts), L, dtype=torch.bool)
    for b, ws in enumerate(words):
        for i, w in enumerate(ws):
            g = torch.Generator().manual_seed(int.from_bytes(hashlib.sha256(w.encode()).digest()[:8], "little") >> 1)
            out[b, i], mask[b, i] = torch.randn(dim, generator=g) / dim ** 0.5, True
    return out, mask


def _layout_scenes(n, size, seed):
    """n textured frames with 2-4 non-overlapping cubes (squares) / cans (discs), often two of the same phrase, and
    usually a grey two-finger gripper. Returns frames (n,3,size,size) and a target table over _LAYOUT_VOCAB:
    boxes (n,P,4,4), valid (n,P,4) — up to 4 instances of each phrase."""
    g = torch.Generator().manual_seed(seed)
    ys, xs = torch.meshgrid(torch.arange(size) + 0.5, torch.arange(size) + 0.5, indexing="ij")
    frames = []
    boxes, valid = torch.zeros(n, len(_LAYOUT_VOCAB), 4, 4), torch.zeros(n, len(_LAYOUT_VOCAB), 4, dtype=torch.bool)
    ri = lambda lo, hi: int(torch.randint(lo, hi, (1,), generator=g))  # noqa: E731
    for i in range(n):
        tex = F.interpolate(torch.rand(1, 3, 6, 6, generator=g), size=(size, size), mode="bilinear")[0]
        img = (torch.rand(3, 1, 1, generator=g) * 0.5 + 0.25 + 0.25 * (tex - 0.5)).clamp(0, 1)
        img = img + 0.05 * torch.randn(3, size, size, generator=g)
        objs = []
        for o in range(ri(2, 5)):
            ph = objs[0][0] if objs and torch.rand(1, generator=g) < 0.35 else _LAYOUT_PHRASES[ri(0, 8)]
            s = ri(size // 16 + 3, size // 6 + 3)
            x0, y0 = ri(0, size - s), ri(0, size - s)
            box = (x0, y0, x0 + s, y0 + s)
            if all(b[2] + 2 <= box[0] or b[0] >= box[2] + 2 or b[3] + 2 <= box[1] or b[1] >= box[3] + 2
                   for _, b in objs):
                objs.append((ph, box))
        if torch.rand(1, generator=g) < 0.8:
            w = ri(size // 8, size // 4)
            x0, y0 = ri(0, size - w), ri(0, size - w)
            objs.append(("gripper", (x0, y0, x0 + w, y0 + w)))
        for ph, (x0, y0, x1, y1) in objs:
            inside = (xs >= x0) & (xs < x1) & (ys >= y0) & (ys < y1)
            if ph == "gripper":  # palm on top, two fingers down
                f = (x1 - x0) / 4
                m = inside & ((ys < y0 + 0.35 * (y1 - y0)) | (xs < x0 + f) | (xs >= x1 - f))
                col = torch.tensor([0.3, 0.3, 0.32])
            else:
                colour, shape = ph.split()
                col = torch.tensor(_LAYOUT_COLOURS[colour])
                r = (x1 - x0) / 2
                m = inside if shape == "cube" else ((xs - x0 - r) ** 2 + (ys - y0 - r) ** 2 < r * r)
            shade = 0.85 + 0.3 * (ys - y0) / (y1 - y0)
            img = torch.where(m, (col[:, None, None] * shade).clamp(0, 1), img)
            p = _LAYOUT_VOCAB.index(ph)
            k = int(valid[i, p].sum())
            boxes[i, p, k], valid[i, p, k] = torch.tensor([x0, y0, x1, y1], dtype=torch.float32), True
        frames.append(img.clamp(0, 1))
    return torch.stack(frames), boxes, valid


def _layout_rows(valid):
    """(frame, phrase) index pairs of the phrases present in each frame: what a caller would query."""
    f, p = valid.any(-1).nonzero(as_tuple=True)
    return f, p


@pytest.fixture(scope="module")
def _layout_trained():
    """Trains on 200 synthetic 64² frames, 8 frames × all 9 phrases a step (absent phrases are negatives)."""
    torch.manual_seed(0)
    frames, boxes, valid = _layout_scenes(200, 64, seed=0)
    text, mask = _layout_text(_LAYOUT_VOCAB)
    model = layout.Localiser(layout.LayoutConfig(image_size=64))
    opt = torch.optim.AdamW(model.parameters(), lr=4e-3, weight_decay=1e-4)
    g = torch.Generator().manual_seed(0)
    P = len(_LAYOUT_VOCAB)
    for _ in range(130):
        f = torch.randint(0, len(frames), (8,), generator=g)
        layout.train_step(model, opt, frames[f], text.expand(8, -1, -1, -1), mask.expand(8, -1, -1),
                          boxes[f], valid[f])
    return model.eval(), boxes[valid]


def test_layout_training_beats_prior_box(_layout_trained):
    model, train_boxes = _layout_trained
    frames, boxes, valid = _layout_scenes(60, 64, seed=1)
    f, p = _layout_rows(valid)
    text, mask = _layout_text(_LAYOUT_VOCAB)
    pred, scores = model.detect(frames[f], text[p], mask[p], max_boxes=8)
    got = layout.box_metrics(pred, scores, boxes[f, p], valid[f, p])
    # Trivial baseline: the mean training box, once per row, fully confident.
    prior = train_boxes.mean(0).expand(len(f), 1, 4)
    base = layout.box_metrics(prior, torch.ones(len(f), 1), boxes[f, p], valid[f, p])
    # measured: recall 0.86, precision 0.90 (model seeds 1, 2: 0.79 / 0.82, 0.49 / 0.78) vs 0.005 / 0.006
    assert got["recall"] >= base["recall"] + 0.35, (got, base)
    assert got["precision"] >= base["precision"] + 0.5, (got, base)


def test_layout_phrase_decides_what_is_found(_layout_trained):
    model, _ = _layout_trained
    frames, boxes, valid = _layout_scenes(60, 64, seed=2)
    text, mask = _layout_text(_LAYOUT_VOCAB)
    pred, _ = model.detect(frames, text.expand(60, -1, -1, -1), mask.expand(60, -1, -1), max_boxes=8)
    top = pred[:, :, 0]                                                   # (frames, phrases, 4)
    own, other = [], []
    for i in range(len(frames)):  # pairs of distinct object phrases present in the same frame
        present = [p for p in valid[i].any(-1).nonzero().flatten().tolist() if _LAYOUT_VOCAB[p] != "gripper"]
        for p in present:
            for q in present:
                if q != p:
                    own.append(layout.box_iou(top[i, p:p + 1], boxes[i, p][valid[i, p]]).max())
                    other.append(layout.box_iou(top[i, p:p + 1], boxes[i, q][valid[i, q]]).max())
    own, other = torch.stack(own), torch.stack(other)
    assert len(own) > 30
    # the best box for a phrase lies on that phrase's object far more often than on another object of the frame
    hit_own, hit_other = (own >= 0.5).float().mean(), (other >= 0.5).float().mean()
    assert hit_own >= hit_other + 0.4 and hit_other <= 0.15, (hit_own, hit_other)


def test_layout_multi_phrase_detect_matches_rows(_layout_trained):
    model, _ = _layout_trained
    frames = _layout_scenes(2, 64, seed=3)[0]
    text, mask = _layout_text(["red cube", "gripper", "blue can"])
    b4, s4 = model.detect(frames, text.expand(2, -1, -1, -1), mask.expand(2, -1, -1), max_boxes=5)
    assert b4.shape == (2, 3, 5, 4) and s4.shape == (2, 3, 5)
    for p in range(3):
        b, s = model.detect(frames, text[p].expand(2, -1, -1), mask[p].expand(2, -1), max_boxes=5)
        assert torch.allclose(b, b4[:, p], atol=1e-4) and torch.allclose(s, s4[:, p], atol=1e-5)
    assert (b4[..., 0::2] >= 0).all() and (b4[..., 0::2] <= 64).all() and (b4[..., 1::2] <= 64).all()


def test_layout_decode_peaks_and_box_nms():
    """Two separate peaks of one phrase are two boxes; a second peak inside the same large box is dropped."""
    model = layout.Localiser(layout.LayoutConfig())
    out = torch.full((1, 5, 8, 8), -9.0)
    out[:, 1:3] = 0.0                                    # log size 0: 4×4-pixel boxes
    out[:, 3:] = 0.0                                     # offset sigmoid(0) = 0.5: cell centres
    out[0, 0, 1, 1], out[0, 0, 1, 5] = 3.0, 2.0          # two identical objects, far apart
    boxes, scores = model.decode(out, 32, 32, max_boxes=3)
    assert scores[0, :2].tolist() == pytest.approx([torch.sigmoid(torch.tensor(3.0)).item(),
                                                    torch.sigmoid(torch.tensor(2.0)).item()])
    assert torch.allclose(boxes[0, :2], torch.tensor([[4.0, 4, 8, 8], [20, 4, 24, 8]]))
    assert scores[0, 2] < 0.01
    out[0, 1:3, 5, 5] = math.log(8)                      # a large 32×32 box centred at (22, 22) ...
    out[0, 0, 5, 5], out[0, 0, 5, 3] = 4.0, 1.0          # ... with a weaker second peak inside it
    out[0, 1:3, 5, 3] = math.log(7)
    boxes, scores = model.decode(out, 32, 32, max_boxes=4)
    kept = boxes[0][scores[0] > 0.35]
    assert len(kept) == 3 and not (layout.box_iou(kept, kept).triu(1) > 0.5).any()


def test_layout_map_exact_cover_overlap_and_threshold():
    boxes = torch.tensor([[[0.0, 0.0, 4.0, 2.0],      # integer corners: exactly 4×2 pixels
                           [2.0, 1.0, 6.0, 3.0],      # overlaps the first on pixels (1, 2..3)
                           [5.4, 5.4, 6.6, 6.6],      # centres 5.5 and 6.5 lie inside: pixels (5..6, 5..6)
                           [0.0, 6.0, 8.0, 8.0]]])    # below the threshold: vanishes
    scores = torch.tensor([[0.5, 0.8, 0.9, 0.34]])
    m = layout.layout_map(boxes, scores, 8, 8)
    assert m.shape == (1, 1, 8, 8)
    want = torch.zeros(8, 8)
    want[0:2, 0:4] = 0.5
    want[1:3, 2:6] = 0.8
    want[5:7, 5:7] = 0.9
    assert torch.equal(m[0, 0], want)
    # leading dims, K = 0, and a threshold that keeps everything
    assert layout.layout_map(boxes.expand(3, 2, 4, 4), scores.expand(3, 2, 4), 8, 8).shape == (3, 2, 1, 8, 8)
    assert layout.layout_map(torch.zeros(2, 0, 4), torch.zeros(2, 0), 5, 7).abs().sum() == 0
    assert layout.layout_map(boxes, scores, 8, 8, threshold=0.0)[0, 0, 7, 0] == pytest.approx(0.34)


def test_layout_augment_boxes_stay_inside_and_probabilities_act():
    g = torch.Generator().manual_seed(0)
    x0y0 = torch.rand(500, 6, 2, generator=g) * 100
    boxes = torch.cat([x0y0, x0y0 + 4 + torch.rand(500, 6, 2, generator=g) * 60], -1).clamp(max=128)
    scores = torch.rand(500, 6, generator=g)
    b, s = layout.augment_boxes(boxes, scores, 128, 96, generator=g, p_translate=1, p_scale=1, p_insert=1)
    assert (b[..., 0] >= 0).all() and (b[..., 2] <= 96).all() and (b[..., 1] >= 0).all() and (b[..., 3] <= 128).all()
    assert (b[..., 2:] >= b[..., :2]).all()
    assert not torch.allclose(b, boxes)
    same = layout.augment_boxes(boxes, scores, 128, 128, p_translate=0, p_scale=0, p_delete=0, p_insert=0)
    assert torch.equal(same[0], boxes) and torch.equal(same[1], scores)
    _, gone = layout.augment_boxes(boxes, scores, 128, 128, p_delete=1, p_insert=0)
    assert gone.abs().sum() == 0
    bi, si = layout.augment_boxes(boxes, torch.zeros(500, 6), 128, 128, p_translate=0, p_scale=0, p_insert=1)
    assert ((si > 0.35).sum(-1) == 1).all()  # exactly one inserted box per row, above the threshold
    assert ((bi[..., 2:] - bi[..., :2]).prod(-1)[si > 0] > 0).all()
    with pytest.raises(ValueError, match="p_delete"):
        layout.augment_boxes(boxes, scores, 128, 128, p_delete=1.5)


def test_layout_group_boxes_and_metrics():
    names = ["red cube", "plate", "red cube", "gripper"]
    boxes = torch.arange(2 * 4 * 4, dtype=torch.float32).view(2, 4, 4)
    valid = torch.tensor([[True, True, False, True], [True, False, True, True]])
    phrases, gb, gv = layout.group_boxes(boxes, valid, names)
    assert phrases == ["red cube", "plate", "gripper"] and gb.shape == (2, 3, 2, 4) and gv.shape == (2, 3, 2)
    assert torch.equal(gb[1, 0], boxes[1, [0, 2]]) and gv[0, 0].tolist() == [True, False]
    assert gv[:, 1, 1].tolist() == [False, False] and gb[:, 1, 1].abs().sum() == 0
    vocab = ["blue can", "gripper", "plate", "red cube"]
    phrases, vb, vv = layout.group_boxes(boxes, valid, names, vocab=vocab)
    assert phrases == vocab and vb.shape == (2, 4, 2, 4) and not vv[:, 0].any()  # absent phrase: a negative
    assert torch.equal(vb[:, 3], gb[:, 0]) and torch.equal(vv[:, 2], gv[:, 1])
    with pytest.raises(ValueError, match="missing"):
        layout.group_boxes(boxes, valid, names, vocab=["plate"])
    gt = torch.tensor([[[0.0, 0, 10, 10], [20, 20, 30, 30]]])
    pred = torch.tensor([[[20.0, 20, 30, 31], [0, 0, 10, 10], [0, 0, 11, 10], [50, 50, 60, 60]]])
    m = layout.box_metrics(pred, torch.tensor([[0.9, 0.8, 0.7, 0.2]]), gt, torch.tensor([[True, True]]))
    assert (m["tp"], m["n_pred"], m["n_gt"]) == (2, 3, 2)  # the duplicate of box 0 is a false positive
    assert m["recall"] == 1.0 and m["precision"] == pytest.approx(2 / 3)


def test_layout_bad_inputs_raise_one_line():
    model = layout.Localiser(layout.LayoutConfig()).eval()
    text, mask = torch.randn(2, 3, 64), torch.ones(2, 3, dtype=torch.bool)
    frames = torch.rand(2, 3, 32, 32)
    cases = [((frames * 255).byte(), text, mask, "dtype"), (frames[:, :2], text, mask, "frames"),
             (frames[0], text, mask, "frames"), (frames, text[:0], mask[:0], "text"),
             (frames, text, torch.zeros(2, 3, dtype=torch.bool), "empty phrase"),
             (frames, torch.randn(2, 3, 32), mask, "text"), (frames, text, mask[:, :2], "mask")]
    for f, t, m, word in cases:
        with pytest.raises(ValueError, match=word) as e:
            model.detect(f, t, m)
        assert "\n" not in str(e.value)
    with pytest.raises(ValueError, match="empty phrase"):
        model.detect(frames[:0], text[:0], mask[:0])
    with pytest.raises(ValueError, match="scores"):
        layout.layout_map(torch.zeros(1, 3, 4), torch.zeros(1, 2), 8, 8)
    with pytest.raises(ValueError, match="gt_boxes"):
        model.loss(frames, text, mask, torch.zeros(2, 2, 4), torch.zeros(2, 3, dtype=torch.bool))


def test_layout_train_step_one_phrase_a_row_and_negatives():
    """The (B,L,D) form ssi.py's loop uses: a finite loss, and all-False rows (negatives) are fine."""
    torch.manual_seed(0)
    model = layout.Localiser(layout.LayoutConfig(image_size=32))
    opt = torch.optim.AdamW(model.parameters(), lr=1e-3)
    text, mask = _layout_text(["red cube", "gripper", "blue can"])
    boxes = torch.tensor([[[4.0, 4, 12, 12], [0, 0, 0, 0]]] * 3)
    valid = torch.tensor([[True, False], [False, False], [True, True]])
    losses = [layout.train_step(model, opt, torch.rand(3, 3, 32, 32), text, mask, boxes, valid) for _ in range(2)]
    assert all(torch.isfinite(torch.tensor(losses))) and model.training


def test_layout_bench_reports_ms():
    r = layout.bench(image_size=64, reps=3, threads=1)
    assert r["ms_per_frame"] > 0 and r["phrases"] == 1


def test_layout_grounding_dino_backend_tiny():
    transformers = pytest.importorskip("transformers")
    words = ["[PAD]", "[UNK]", "[CLS]", "[SEP]", "[MASK]", ".", "red", "blue", "cube", "gripper"]
    tok = transformers.BertTokenizerFast(vocab={w: i for i, w in enumerate(words)})
    cfg = transformers.GroundingDinoConfig(
        backbone_config=transformers.SwinConfig(image_size=64, patch_size=4, embed_dim=8, depths=[1, 1],
                                                num_heads=[1, 1], window_size=4, out_features=["stage1", "stage2"]),
        text_config=transformers.BertConfig(vocab_size=len(words), hidden_size=16, num_hidden_layers=1,
                                            num_attention_heads=1, intermediate_size=16, max_position_embeddings=32),
        num_queries=10, encoder_layers=1, decoder_layers=2, d_model=32, encoder_ffn_dim=32, decoder_ffn_dim=32,
        encoder_attention_heads=2, decoder_attention_heads=2, num_feature_levels=2, encoder_n_points=1,
        decoder_n_points=1, max_text_len=32)
    torch.manual_seed(0)
    backend = layout.GroundingDinoBackend(transformers.GroundingDinoForObjectDetection(cfg), tok, resize=64)
    boxes, scores = backend.detect(torch.rand(2, 3, 48, 64), ["red cube", "gripper"], max_boxes=12)
    assert boxes.shape == (2, 12, 4) and scores.shape == (2, 12)  # 10 queries, padded to 12
    assert (scores[:, :10] > 0).all() and (scores[:, 10:] == 0).all() and (scores[:, :-1] >= scores[:, 1:]).all()
    assert (boxes[..., 0::2] <= 64).all() and (boxes[..., 1::2] <= 48).all() and (boxes >= 0).all()
    assert layout.layout_map(boxes, scores, 48, 64).shape == (2, 1, 48, 64)
    with pytest.raises(ValueError, match="phrases"):
        backend.detect(torch.rand(2, 3, 48, 64), ["red cube", ""])
