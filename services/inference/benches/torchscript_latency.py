#!/usr/bin/env python3
"""TorchScript column of `cargo bench -p inference --bench inference_latency`.

The paper ran its policy with LibTorch; this is the same path from Python: the bench's ONNX
graphs are rebuilt as torch modules from their initialisers (the same weights, node by node:
MatMul/Gemm/Add/Elu/Relu), chained as the policy config chains them (encoder outputs
concatenated into the actor input), compiled with torch.jit.trace + torch.jit.freeze, and run
on one thread (torch.set_num_threads(1)) under torch.inference_mode().

Reads a JSON spec on stdin (written by the bench):
  {"iterations": N, "warmup": W,
   "models": [{"file": "...onnx", "inputs": [{"name": "...", "parts": [
        {"external": SIZE} | {"model": INDEX, "output": "NAME"}]}]}],
   "action": {"model": INDEX, "output": "NAME"}}
Prints one JSON line: {"ok": true, "torch": VERSION, "samples_ns": [...]} or
{"ok": false, "reason": "..."}. It also checks the traced graph against the untraced one.
"""

import json
import sys
import time
import warnings

# torch.jit is deprecated upstream but is exactly the LibTorch path the paper measured.
warnings.filterwarnings("ignore", category=FutureWarning)


def fail(reason):
    print(json.dumps({"ok": False, "reason": reason}))
    sys.exit(0)


try:
    import numpy as np
    import onnx
    from onnx import helper, numpy_helper
except ImportError as e:  # pragma: no cover - environment dependent
    fail(f"python packages missing ({e}); run tools/scripts/setup.sh")
try:
    import torch
except ImportError as e:
    fail(f"torch is not installed ({e}); run tools/scripts/setup.sh --with-torch (~5 GB)")


class OnnxGraph(torch.nn.Module):
    """One ONNX graph of MatMul/Gemm/Add/Elu/Relu nodes as torch ops."""

    def __init__(self, path):
        super().__init__()
        model = onnx.load(path)
        g = model.graph
        self.params = torch.nn.ParameterDict()
        self.names = {}
        for i, init in enumerate(g.initializer):
            key = f"p{i}"
            self.params[key] = torch.nn.Parameter(
                torch.from_numpy(numpy_helper.to_array(init).astype(np.float32).copy()),
                requires_grad=False,
            )
            self.names[init.name] = key
        self.inputs = [i.name for i in g.input if i.name not in self.names]
        self.outputs = [o.name for o in g.output]
        self.nodes = []
        for n in g.node:
            attrs = {a.name: helper.get_attribute_value(a) for a in n.attribute}
            if n.op_type not in ("MatMul", "Gemm", "Add", "Elu", "Relu"):
                raise ValueError(f"{path}: unsupported op {n.op_type}")
            self.nodes.append((n.op_type, list(n.input), n.output[0], attrs))

    def forward(self, *xs):
        env = {name: x for name, x in zip(self.inputs, xs)}

        def get(name):
            return self.params[self.names[name]] if name in self.names else env[name]

        for op, ins, out, attrs in self.nodes:
            a = [get(i) for i in ins]
            if op == "MatMul":
                y = a[0] @ a[1]
            elif op == "Gemm":
                A = a[0].t() if attrs.get("transA", 0) else a[0]
                B = a[1].t() if attrs.get("transB", 0) else a[1]
                y = attrs.get("alpha", 1.0) * (A @ B)
                if len(a) > 2:
                    y = y + attrs.get("beta", 1.0) * a[2]
            elif op == "Add":
                y = a[0] + a[1]
            elif op == "Elu":
                y = torch.nn.functional.elu(a[0], alpha=attrs.get("alpha", 1.0))
            else:
                y = torch.relu(a[0])
            env[out] = y
        return tuple(env[o] for o in self.outputs)


class Chain(torch.nn.Module):
    """The config's model graph: external inputs in, the action out."""

    def __init__(self, spec):
        super().__init__()
        self.graphs = torch.nn.ModuleList([OnnxGraph(m["file"]) for m in spec["models"]])
        self.spec = spec

    def forward(self, *externals):
        ext = list(externals)
        k = 0
        outs = []
        for m, g in zip(self.spec["models"], self.graphs):
            feeds = []
            for inp in m["inputs"]:
                parts = []
                for p in inp["parts"]:
                    if "external" in p:
                        parts.append(ext[k])
                        k += 1
                    else:
                        idx = self.graphs[p["model"]].outputs.index(p["output"])
                        parts.append(outs[p["model"]][idx].reshape(1, -1))
                feeds.append(torch.cat(parts, dim=1) if len(parts) > 1 else parts[0])
            outs.append(g(*feeds))
        a = self.spec["action"]
        return outs[a["model"]][self.graphs[a["model"]].outputs.index(a["output"])]


def main():
    spec = json.load(sys.stdin)
    torch.set_num_threads(1)
    torch.set_num_interop_threads(1)
    chain = Chain(spec).eval()
    sizes = [p["external"] for m in spec["models"] for i in m["inputs"] for p in i["parts"] if "external" in p]
    gen = torch.Generator().manual_seed(0)
    externals = tuple(torch.randn(1, n, generator=gen) for n in sizes)
    with torch.inference_mode():
        eager = chain(*externals)
        traced = torch.jit.freeze(torch.jit.trace(chain, externals, check_trace=False).eval())
        scripted_out = traced(*externals)
        if not torch.allclose(eager, scripted_out, atol=1e-5):
            fail("the traced TorchScript graph disagrees with the eager one")
        for _ in range(spec["warmup"]):
            traced(*externals)
        samples = []
        clock = time.perf_counter_ns
        for _ in range(spec["iterations"]):
            t0 = clock()
            traced(*externals)
            samples.append(clock() - t0)
    print(json.dumps({"ok": True, "torch": torch.__version__, "samples_ns": samples}))


if __name__ == "__main__":
    try:
        main()
    except Exception as e:  # the bench prints the reason in its TorchScript column
        fail(f"{type(e).__name__}: {e}")
