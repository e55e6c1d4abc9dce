"""Independent numpy references for the text encoders' tests (float64).

    reference.py minilm DIR SENTENCE...             # all-MiniLM-L6-v2 files in DIR
    reference.py clip WEIGHTS TOKENIZER SENTENCE... # OpenAI-layout CLIP text tower

Prints a JSON list of embeddings. The tokenisers are written out here from
their definitions (BERT basic + WordPiece; a word-level vocabulary for the
test's CLIP), not taken from the `tokenizers` library the Rust code uses.
"""
import json
import math
import re
import struct
import sys
import unicodedata

import numpy as np

DTYPES = {"F32": np.float32, "F16": np.float16, "I64": np.int64}


def read_safetensors(path):
    with open(path, "rb") as f:
        data = f.read()
    (n,) = struct.unpack("<Q", data[:8])
    header = json.loads(data[8 : 8 + n])
    out = {}
    for name, info in header.items():
        if name == "__metadata__" or info["dtype"] not in DTYPES:
            continue
        a, b = info["data_offsets"]
        arr = np.frombuffer(data[8 + n + a : 8 + n + b], dtype=DTYPES[info["dtype"]]).reshape(info["shape"])
        out[name] = arr.astype(np.float64) if arr.dtype != np.int64 else arr
    return out


def layer_norm(x, w, b, eps):
    mu = x.mean(-1, keepdims=True)
    var = ((x - mu) ** 2).mean(-1, keepdims=True)
    return (x - mu) / np.sqrt(var + eps) * w + b


def softmax(x):
    x = x - x.max(-1, keepdims=True)
    e = np.exp(x)
    return e / e.sum(-1, keepdims=True)


def attend(q, k, v, heads, bias):
    L, d = q.shape
    split = lambda t: t.reshape(L, heads, d // heads).transpose(1, 0, 2)
    q, k, v = split(q), split(k), split(v)
    p = softmax(q @ k.transpose(0, 2, 1) / math.sqrt(d // heads) + bias)
    return (p @ v).transpose(1, 0, 2).reshape(L, d)


# --- BERT (uncased) tokenisation: clean, lowercase, strip accents, split on
# whitespace and punctuation, then greedy longest-match WordPiece.
def is_punct(ch):
    cp = ord(ch)
    if 33 <= cp <= 47 or 58 <= cp <= 64 or 91 <= cp <= 96 or 123 <= cp <= 126:
        return True
    return unicodedata.category(ch).startswith("P")


def bert_tokens(text, vocab):
    text = unicodedata.normalize("NFD", text.lower())
    text = "".join(c for c in text if unicodedata.category(c) != "Mn")
    words, cur = [], ""
    for ch in text:
        if ch.isspace():
            words.append(cur)
            cur = ""
        elif is_punct(ch):
            words += [cur, ch]
            cur = ""
        else:
            cur += ch
    words.append(cur)
    ids = [vocab["[CLS]"]]
    for w in filter(None, words):
        start, pieces = 0, []
        while start < len(w):
            end = len(w)
            while end > start:
                piece = ("##" if start else "") + w[start:end]
                if piece in vocab:
                    pieces.append(vocab[piece])
                    break
                end -= 1
            if end == start:
                pieces = [vocab["[UNK]"]]
                break
            start = end
        ids += pieces
    return ids + [vocab["[SEP]"]]


def minilm(folder, sentences):
    w = read_safetensors(f"{folder}/model.safetensors")
    cfg = json.load(open(f"{folder}/config.json"))
    vocab = json.load(open(f"{folder}/tokenizer.json"))["model"]["vocab"]
    heads, eps = cfg["num_attention_heads"], cfg["layer_norm_eps"]
    erf = np.vectorize(math.erf)
    out = []
    for s in sentences:
        ids = bert_tokens(s, vocab)
        L = len(ids)
        x = w["embeddings.word_embeddings.weight"][ids] + w["embeddings.position_embeddings.weight"][:L] + w["embeddings.token_type_embeddings.weight"][0]
        x = layer_norm(x, w["embeddings.LayerNorm.weight"], w["embeddings.LayerNorm.bias"], eps)
        for i in range(cfg["num_hidden_layers"]):
            p = f"encoder.layer.{i}."
            lin = lambda t, n: t @ w[p + n + ".weight"].T + w[p + n + ".bias"]
            ln = lambda t, n: layer_norm(t, w[p + n + ".weight"], w[p + n + ".bias"], eps)
            a = attend(lin(x, "attention.self.query"), lin(x, "attention.self.key"), lin(x, "attention.self.value"), heads, 0.0)
            x = ln(x + lin(a, "attention.output.dense"), "attention.output.LayerNorm")
            h = lin(x, "intermediate.dense")
            h = 0.5 * h * (1.0 + erf(h / math.sqrt(2.0)))
            x = ln(x + lin(h, "output.dense"), "output.LayerNorm")
        e = x.mean(0)
        out.append((e / np.linalg.norm(e)).tolist())
    return out


def clip(weights, tokenizer, sentences):
    w = read_safetensors(weights)
    tok = json.load(open(tokenizer))
    vocab = tok["model"]["vocab"]
    width = w["token_embedding.weight"].shape[1]
    heads = width // 64
    layers = len({k.split(".")[2] for k in w if k.startswith("transformer.resblocks.")})
    out = []
    for s in sentences:
        words = re.findall(r"\w+|[^\w\s]+", s)
        ids = [vocab["<|startoftext|>"]] + [vocab.get(t, vocab["<unk>"]) for t in words] + [vocab["<|endoftext|>"]]
        L = len(ids)
        x = w["token_embedding.weight"][ids] + w["positional_embedding"][:L]
        causal = np.triu(np.full((L, L), -np.inf), 1)
        for i in range(layers):
            p = f"transformer.resblocks.{i}."
            ln = lambda t, n: layer_norm(t, w[p + n + ".weight"], w[p + n + ".bias"], 1e-5)
            lin = lambda t, n: t @ w[p + n + ".weight"].T + w[p + n + ".bias"]
            qkv = ln(x, "ln_1") @ w[p + "attn.in_proj_weight"].T + w[p + "attn.in_proj_bias"]
            q, k, v = np.split(qkv, 3, axis=-1)
            x = x + lin(attend(q, k, v, heads, causal), "attn.out_proj")
            h = lin(ln(x, "ln_2"), "mlp.c_fc")
            x = x + lin(h / (1.0 + np.exp(-1.702 * h)), "mlp.c_proj")
        x = layer_norm(x, w["ln_final.weight"], w["ln_final.bias"], 1e-5)
        out.append((x[int(np.argmax(ids))] @ w["text_projection"]).tolist())
    return out


if __name__ == "__main__":
    kind = sys.argv[1]
    if kind == "minilm":
        print(json.dumps(minilm(sys.argv[2], sys.argv[3:])))
    elif kind == "clip":
        print(json.dumps(clip(sys.argv[2], sys.argv[3], sys.argv[4:])))
    else:
        sys.exit(f"unknown encoder {kind}")
