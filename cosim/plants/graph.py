"""The ordering graph of a system: the Gauss-Seidel order of its components, the graph of connections and direct
feedthrough over COMPONENT.VARIABLE names, its cycles (the algebraic loops) and what reaches what.

An algebraic loop is a cycle of connections (output -> input) and direct feedthrough (input -> output of the same
component at the same instant: FMI ModelStructure <Outputs> dependencies).
"""
from __future__ import annotations

from typing import Mapping, Sequence

from cosim.plants.base import Plant
from cosim.plants.connections import Interface, Wire

Graph = Mapping[str, set[str]]


def feedthrough_graph(components: Mapping[str, Plant], interfaces: Mapping[str, Interface],
                      wires: Sequence[Sequence[Wire]]) -> dict[str, set[str]]:
    """Edges output -> input (connections) and input -> output (direct feedthrough), as COMPONENT.VARIABLE;
    `wires[i]` are the wires into the i-th of `components`."""
    names = tuple(components)
    graph: dict[str, set[str]] = {}
    for i, into in enumerate(wires):
        for w in into:
            graph.setdefault(w.start, set()).add(f"{names[i]}.{w.end}")
    for n, plant in components.items():
        for y in plant.output_names:
            for u in interfaces[n].depends(y, plant.input_names):
                graph.setdefault(f"{n}.{u}", set()).add(f"{n}.{y}")
    return graph


def reachable(graph: Graph, start: str) -> set[str]:
    """Every node reachable from `start` along the edges of `graph` (`start` included)."""
    seen, todo = {start}, [start]
    while todo:
        for nxt in graph.get(todo.pop(), ()):
            if nxt not in seen:
                seen.add(nxt)
                todo.append(nxt)
    return seen


def cycles(graph: Graph) -> list[list[str]]:
    """The strongly connected components of `graph` that contain a cycle, each as one cycle through it."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    found: list[list[str]] = []

    def visit(v: str) -> None:  # Tarjan's algorithm
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in sorted(graph.get(v, ())):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            scc = []
            while True:
                w = stack.pop()
                on.discard(w)
                scc.append(w)
                if w == v:
                    break
            if len(scc) > 1 or v in graph.get(v, ()):
                found.append(cycle_in(set(scc), graph))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return found


def cycle_in(scc: set[str], graph: Graph) -> list[str]:
    """One cycle through the strongly connected `scc`, from its smallest node, following the smallest successor
    inside it until a node repeats."""
    path, seen, v = [], {}, min(scc)
    while v not in seen:
        seen[v] = len(path)
        path.append(v)
        v = min(w for w in graph.get(v, ()) if w in scc)
    return path[seen[v]:]


def gauss_seidel_order(wires: Sequence[Sequence[Wire]]) -> list[int]:
    """Topological order of the components by connection (`wires[i]`: the wires into component i); in a cycle
    the first declared of those left goes first (its inputs from the others then hold the last values)."""
    sources = [{w.source for w in ws if w.source != i} for i, ws in enumerate(wires)]
    order: list[int] = []
    left = list(range(len(wires)))
    while left:
        ready = [i for i in left if not (sources[i] & set(left))]
        chosen = ready[0] if ready else left[0]
        order.append(chosen)
        left.remove(chosen)
    return order
