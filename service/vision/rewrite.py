"""Rewrite a float ONNX graph into one onnxruntime's CPU kernels run well (:func:`optimize_model`).

It is
exact up to float rounding (cosine ≥ 0.99999 against OpenCV on real faces):

- ``Constant`` and ``Reshape``-of-initializer nodes become initializers; ``Dropout``/``Identity`` go.
- ``BatchNormalization`` folds into the ``Conv``/``Gemm``/``MatMulNBits`` before it, or into a ``Gemm``
  after it (through a ``Flatten``).
- ``PRelu`` with a per-channel slope is the one op that made SFace slow: onnxruntime's kernel is a scalar
  loop (16 of SFace's 27 ms) and it breaks the NCHWc layout chain (a reorder out and back in around every
  one). It is rewritten with ops the NCHWc transformer keeps in blocked layout (see :func:`_rewrite_prelu`).

:func:`scales_as_depthwise` (exact too) prepares the result for :mod:`service.vision.quantize`.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import onnx
from onnx import helper, numpy_helper

from service.vision.convert import MS_DOMAIN, int_attr, node_attrs

__all__ = ["optimize_model", "scales_as_depthwise"]


class _Graph:
    """A mutable view of a graph: its node list and its initializers as numpy arrays."""

    def __init__(self, graph: onnx.GraphProto) -> None:
        self.graph = graph
        self.nodes: list[onnx.NodeProto] = list(graph.node)
        self.inits: dict[str, np.ndarray] = {t.name: numpy_helper.to_array(t) for t in graph.initializer}
        self.outputs = {o.name for o in graph.output}
        self._inputs = {i.name for i in graph.input}  # an initializer listed as input can be overridden
        self._names = {t.name for t in graph.initializer} | self._inputs
        self._names |= {name for node in graph.node for name in [*node.input, *node.output]}

    def fresh(self, base: str) -> str:
        """A tensor name not used anywhere in the graph (deterministic: ``base``, ``base_1``, …)."""
        name, k = base, 0
        while name in self._names:
            k += 1
            name = f"{base}_{k}"
        self._names.add(name)
        return name

    def add_init(self, base: str, value: np.ndarray) -> str:
        name = self.fresh(base)
        self.inits[name] = value
        return name

    def producer(self, name: str) -> onnx.NodeProto | None:
        return next((n for n in self.nodes if name in n.output), None)

    def consumers(self, name: str) -> list[onnx.NodeProto]:
        return [n for n in self.nodes if name in n.input]

    def sole_consumer(self, name: str) -> onnx.NodeProto | None:
        """The only node reading ``name``, if there is exactly one and ``name`` is not a graph output."""
        users = self.consumers(name)
        return users[0] if len(users) == 1 and name not in self.outputs else None

    def is_const(self, name: str) -> bool:
        return name in self.inits and name not in self._inputs

    def replace_uses(self, old: str, new: str) -> None:
        for node in self.nodes:
            for i, name in enumerate(node.input):
                if name == old:
                    node.input[i] = new

    def commit(self) -> None:
        used = {name for node in self.nodes for name in node.input} | self.outputs
        del self.graph.node[:]
        self.graph.node.extend(self.nodes)
        del self.graph.initializer[:]
        self.graph.initializer.extend(
            numpy_helper.from_array(np.ascontiguousarray(value), name)
            for name, value in self.inits.items()
            if name in used
        )
        del self.graph.value_info[:]


def _training_mode(g: _Graph, node: onnx.NodeProto) -> bool:
    """Whether a Dropout may be in training mode (an input that is not a constant False)."""
    if node.op_type != "Dropout" or len(node.input) < 3 or not node.input[2]:
        return False
    return not (g.is_const(node.input[2]) and not bool(g.inits[node.input[2]].any()))


def _fold_constant_nodes(g: _Graph) -> None:
    """Constants and Reshapes of initializers become initializers; Dropout (inference) and Identity go."""
    kept = []
    for node in g.nodes:
        if node.output[0] in g.outputs:
            kept.append(node)
        elif node.op_type == "Constant" and len(node.attribute) == 1 and node.attribute[0].name == "value":
            g.inits[node.output[0]] = numpy_helper.to_array(node.attribute[0].t)
        elif (
            node.op_type == "Reshape"
            and all(g.is_const(n) for n in node.input)
            and int_attr(node, "allowzero", 0) == 0
        ):
            data, shape = g.inits[node.input[0]], g.inits[node.input[1]].astype(np.int64)
            target = [int(d) if d != 0 else data.shape[i] for i, d in enumerate(shape)]
            g.inits[node.output[0]] = data.reshape(target)
        elif (
            node.op_type in ("Dropout", "Identity")
            and not any(node.output[1:])  # Dropout's mask output unused
            and not _training_mode(g, node)
        ):
            g.replace_uses(node.output[0], node.input[0])
        else:
            kept.append(node)
    g.nodes = kept


def _bn_affine(g: _Graph, bn: onnx.NodeProto) -> tuple[np.ndarray, np.ndarray] | None:
    """``BatchNormalization`` (inference) as ``y = a * x + c`` per channel, in float64."""
    if len(bn.input) < 5 or not all(g.is_const(n) for n in bn.input[1:5]) or any(bn.output[1:]):
        return None
    scale, bias, mean, var = (g.inits[n].astype(np.float64).reshape(-1) for n in bn.input[1:5])
    eps = float(node_attrs(bn).get("epsilon", 1e-5))  # type: ignore[arg-type]
    a = scale / np.sqrt(var + eps)
    return a, bias - mean * a


def _fold_bn_into_producer(g: _Graph, bn: onnx.NodeProto, a: np.ndarray, c: np.ndarray) -> bool:
    p = g.producer(bn.input[0])
    if p is None or g.sole_consumer(bn.input[0]) is not bn:
        return False
    if p.op_type == "Conv" and g.is_const(p.input[1]) and g.inits[p.input[1]].shape[0] == a.size:
        w = g.inits[p.input[1]].astype(np.float64)
        row = (-1,) + (1,) * (w.ndim - 1)
    elif p.op_type == "Gemm" and g.is_const(p.input[1]) and int_attr(p, "transB", 0) == 1:
        if node_attrs(p).get("alpha", 1.0) != 1.0 or node_attrs(p).get("beta", 1.0) != 1.0:
            return False
        w = g.inits[p.input[1]].astype(np.float64)
        row = (-1, 1)
    elif p.op_type == "MatMulNBits" and p.domain == MS_DOMAIN and g.is_const(p.input[2]):
        # Scaling output row n scales that row's block scales, stored (N, blocks); the codes stay as they are.
        w = g.inits[p.input[2]].astype(np.float64)
        row = (-1, 1)
        if w.ndim != 2:
            return False
    else:
        return False
    if w.shape[0] != a.size:
        return False
    bias_index = 5 if p.op_type == "MatMulNBits" else 2
    has_bias = len(p.input) > bias_index and p.input[bias_index]
    if has_bias and not g.is_const(p.input[bias_index]):
        return False
    b = g.inits[p.input[bias_index]].astype(np.float64).reshape(-1) if has_bias else np.zeros(a.size)
    weight_index = 2 if p.op_type == "MatMulNBits" else 1
    p.input[weight_index] = g.add_init(f"{bn.output[0]}_weight", (w * a.reshape(row)).astype(np.float32))
    bias_name = g.add_init(f"{bn.output[0]}_bias", (b * a + c).astype(np.float32))
    while len(p.input) <= bias_index:
        p.input.append("")
    p.input[bias_index] = bias_name
    p.output[0] = bn.output[0]
    g.nodes.remove(bn)
    return True


def _fold_bn_into_gemm_after(g: _Graph, bn: onnx.NodeProto, a: np.ndarray, c: np.ndarray) -> bool:
    """``Gemm(Flatten(BN(x)), W^T, b)`` → ``Gemm(Flatten(x), (W·diag(a))^T, b + W·c)``."""
    user = g.sole_consumer(bn.output[0])
    flatten = None
    if user is not None and user.op_type == "Flatten" and int_attr(user, "axis", 1) == 1:
        flatten, user = user, g.sole_consumer(user.output[0])
    if user is None or user.op_type != "Gemm" or not g.is_const(user.input[1]):
        return False
    attrs = node_attrs(user)
    if attrs.get("transA", 0) != 0 or attrs.get("transB", 0) != 1 or attrs.get("alpha", 1.0) != 1.0:
        return False
    if attrs.get("beta", 1.0) != 1.0 or user.input[0] != (flatten.output[0] if flatten else bn.output[0]):
        return False
    w = g.inits[user.input[1]].astype(np.float64)  # (N, K), K = channels × spatial, channel-major
    if w.shape[1] % a.size != 0:
        return False
    has_bias = len(user.input) > 2 and user.input[2]
    if has_bias and not g.is_const(user.input[2]):
        return False
    b = g.inits[user.input[2]].astype(np.float64).reshape(-1) if has_bias else np.zeros(w.shape[0])
    spatial = w.shape[1] // a.size
    ak, ck = np.repeat(a, spatial), np.repeat(c, spatial)
    user.input[1] = g.add_init(f"{user.output[0]}_weight", (w * ak[None, :]).astype(np.float32))
    bias_name = g.add_init(f"{user.output[0]}_bias", (b + w @ ck).astype(np.float32))
    if len(user.input) > 2:
        user.input[2] = bias_name
    else:
        user.input.append(bias_name)
    g.replace_uses(bn.output[0], bn.input[0])
    g.nodes.remove(bn)
    return True


def _fold_batchnorm(g: _Graph) -> None:
    changed = True
    while changed:
        changed = False
        for bn in [n for n in g.nodes if n.op_type == "BatchNormalization"]:
            affine = _bn_affine(g, bn)
            if affine is None:
                continue
            if _fold_bn_into_producer(g, bn, *affine) or _fold_bn_into_gemm_after(g, bn, *affine):
                changed = True


def _conv_is_cheap(g: _Graph, conv: onnx.NodeProto) -> bool:
    """Whether computing ``conv`` twice costs less than two elementwise passes over its output.

    Stride-1 convs with at most 32 multiply-adds per output (SFace's stem, its first pointwise conv, its
    narrow stride-1 depthwise convs) are memory-bound: a second copy costs about one pass over the output.
    A strided conv reads 4× what it writes, so it is not cheap; wide (512+) depthwise layers are small
    tensors where both choices measured the same.
    """
    w = g.inits[conv.input[1]]
    strides = node_attrs(conv).get("strides", [1, 1])
    stride_one = isinstance(strides, list) and all(s == 1 for s in strides)
    return stride_one and int(np.prod(w.shape[1:])) <= 32 and w.shape[0] <= 256


def _bn_node(g: _Graph, x: str, scale: np.ndarray, out: str) -> onnx.NodeProto:
    """A per-channel scale as exact ``BatchNormalization`` (mean 0, var 1, eps 0); NCHWc keeps it blocked."""
    n = scale.size
    names = [
        g.add_init(f"{out}_scale", scale.astype(np.float32)),
        g.add_init(f"{out}_zero", np.zeros(n, np.float32)),
        g.add_init(f"{out}_mean", np.zeros(n, np.float32)),
        g.add_init(f"{out}_var", np.ones(n, np.float32)),
    ]
    return helper.make_node("BatchNormalization", [x, *names], [out], epsilon=0.0)


def _flip_channels(g: _Graph, producer: onnx.NodeProto, read: str, sign: np.ndarray) -> bool:
    """Negate channels of ``producer`` where ``sign`` is -1, and undo it in every conv reading ``read``.

    Exact in floating point (negation commutes with rounding). ``read`` is the tensor downstream of the
    producer whose readers must compensate; returns False, changing nothing, if one is not a conv.
    """
    users = g.consumers(read)
    for user in users:
        if user.op_type != "Conv" or not g.is_const(user.input[1]) or list(user.input).count(read) != 1:
            return False
        if user.input[0] != read:
            return False
        w, group = g.inits[user.input[1]], int_attr(user, "group", 1)
        if not (group == 1 and w.shape[1] == sign.size) and not (
            group == w.shape[0] == sign.size and w.shape[1] == 1
        ):
            return False
    w = g.inits[producer.input[1]]
    producer.input[1] = g.add_init(
        f"{producer.output[0]}_w_flipped", (w * sign.reshape(-1, 1, 1, 1)).astype(np.float32)
    )
    producer.input[2] = g.add_init(
        f"{producer.output[0]}_b_flipped", (g.inits[producer.input[2]] * sign).astype(np.float32)
    )
    for user in users:
        w, group = g.inits[user.input[1]], int_attr(user, "group", 1)
        shape = (1, -1, 1, 1) if group == 1 else (-1, 1, 1, 1)
        user.input[1] = g.add_init(
            f"{user.output[0]}_w_flipped", (w * sign.reshape(shape)).astype(np.float32)
        )
    return True


def _rewrite_prelu(
    g: _Graph, *, recompute: Callable[[_Graph, onnx.NodeProto], bool] = _conv_is_cheap
) -> None:
    """Replace per-channel ``PRelu(x)`` after a ``Conv`` with ops onnxruntime keeps in NCHWc layout.

    For a slope ``s ≤ 1``: ``PRelu(x) = s·x + Relu((1 - s)·x)``. Both per-channel scales are written as
    ``BatchNormalization``, which the NCHWc transformer turns into blocked depthwise 1×1 convolutions; the
    ``Relu`` fuses into the first and the ``Add`` into the second, so a PRelu costs two blocked passes with
    no layout change. When the producing conv is cheap (:func:`_conv_is_cheap`) the scales go into copies of
    the conv itself instead (``Conv_{s·W}(in) + Relu(Conv_{(1-s)·W}(in))``), saving the passes over ``x``.

    A channel with ``s > 1`` is negated in the producing conv and in every conv that reads the PRelu
    (exact in floating point): with ``x' = -x``, ``-PRelu(x) = s·x' + Relu((1 - s)·x')`` for ``s > 1``, the
    same formula. If that is not possible, or the producer is not a conv, the PRelu is left as it is.
    """
    i = 0
    while i < len(g.nodes):
        node = g.nodes[i]
        i += 1
        if node.op_type != "PRelu" or not g.is_const(node.input[1]):
            continue
        x, y = node.input[0], node.output[0]
        producer = g.producer(x)
        slope = g.inits[node.input[1]]
        if producer is None or producer.op_type != "Conv" or not g.is_const(producer.input[1]):
            continue
        channels = g.inits[producer.input[1]].shape[0]
        if slope.size != channels or slope.shape not in ((channels,), (channels, 1, 1), (1, channels, 1, 1)):
            continue
        if g.sole_consumer(x) is not node or y in g.outputs:
            continue
        if len(producer.input) < 3 or not producer.input[2]:
            bias = g.add_init(f"{x}_bias", np.zeros(channels, np.float32))
            del producer.input[2:]
            producer.input.append(bias)
        elif not g.is_const(producer.input[2]):
            continue
        s = slope.astype(np.float64).reshape(-1)
        # Every reader of `y` is a conv compensated by _flip_channels and `y` is no graph output, so the
        # sign change is invisible outside this rewrite.
        if (s > 1).any() and not _flip_channels(g, producer, y, np.where(s > 1, -1.0, 1.0)):
            continue
        linear, relu_in = g.fresh(f"{y}_linear"), g.fresh(f"{y}_relu_in")
        relu_out = g.fresh(f"{y}_relu")
        if recompute(g, producer):
            w, b = (
                g.inits[producer.input[1]].astype(np.float64),
                g.inits[producer.input[2]].astype(np.float64),
            )
            copies = []
            for out, k in ((linear, s), (relu_in, 1.0 - s)):
                wk = g.add_init(f"{out}_weight", (w * k.reshape(-1, 1, 1, 1)).astype(np.float32))
                bk = g.add_init(f"{out}_bias", (b * k).astype(np.float32))
                copy = helper.make_node("Conv", [producer.input[0], wk, bk], [out])
                copy.attribute.extend(producer.attribute)
                copies.append(copy)
            new = copies
            g.nodes.remove(producer)
        else:
            new = [_bn_node(g, x, s, linear), _bn_node(g, x, 1.0 - s, relu_in)]
        new += [
            helper.make_node("Relu", [relu_in], [relu_out]),
            helper.make_node("Add", [linear, relu_out], [y]),
        ]
        at = g.nodes.index(node)
        g.nodes[at : at + 1] = new
        i = at + len(new)


def optimize_model(model: onnx.ModelProto) -> onnx.ModelProto:
    """Rewrite a float (dequantized) model for onnxruntime's CPU kernels; see the module docstring.

    The result computes the same function up to float rounding. The argument is left untouched.
    """
    out = onnx.ModelProto()
    out.CopyFrom(model)
    g = _Graph(out.graph)
    _fold_constant_nodes(g)
    _fold_batchnorm(g)
    _rewrite_prelu(g)
    g.commit()
    onnx.checker.check_model(out)
    return out


# -- int8 ---------------------------------------------------------------------------------------------


def scales_as_depthwise(model: onnx.ModelProto) -> onnx.ModelProto:
    """Every constant ``BatchNormalization`` as a depthwise 1×1 ``Conv`` (exact up to float rounding).

    onnxruntime has no quantized BatchNormalization (it would dequantize, scale, requantize), but it has
    a quantized depthwise convolution: after :func:`optimize_model` the remaining BatchNormalizations are the
    per-channel scales of the PRelu rewrite. Every node also gets a name (its op and first output) so a
    quantization can name the nodes it keeps in float.
    """
    out = onnx.ModelProto()
    out.CopyFrom(model)
    g = _Graph(out.graph)
    for i, node in enumerate(g.nodes):
        affine = _bn_affine(g, node) if node.op_type == "BatchNormalization" else None
        if affine is not None:
            a, c = affine
            weight = g.add_init(f"{node.output[0]}_dw_weight", a.reshape(-1, 1, 1, 1).astype(np.float32))
            bias = g.add_init(f"{node.output[0]}_dw_bias", c.astype(np.float32))
            g.nodes[i] = helper.make_node(
                "Conv", [node.input[0], weight, bias], [node.output[0]], group=a.size, kernel_shape=[1, 1]
            )
    for node in g.nodes:
        node.name = node.name or f"{node.op_type}_{node.output[0]}"
    g.commit()
    onnx.checker.check_model(out)
    return out
