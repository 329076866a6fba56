"""Model facts for `meter-edge info` (torch side: MACs need a forward pass)."""
from typing import Optional, Sequence, Union

from .cards import get_dataset
from .paper import PAPER_MACS_G, PAPER_PARAMS_M
from .sizes import output_size, parse_input_size
from .variants import get_variant


def model_info(variant: str, dataset: str = "nyu", input_size: Optional[Union[str, Sequence[int]]] = None,
               layers: bool = False) -> dict:
    """Parameters, output size and MACs of ``variant`` at ``input_size`` (default: the dataset's)."""
    v = get_variant(variant)
    d = get_dataset(dataset)
    size = parse_input_size(input_size) if input_size else d.input_size
    from .deps import require

    require("torch", "counting MACs")
    from .macs import count_macs
    from .model import count_trainable_params, create_model

    model = create_model(v.name)
    report = count_macs(model, size)
    paper_macs = PAPER_MACS_G[d.name].get(v.name) if tuple(size) == tuple(d.input_size) else None
    out = {
        "variant": v.name,
        "dataset": d.name,
        "input_size": list(size),
        "output_size": list(output_size(size)),
        "output_unit": d.output_unit,
        "params": count_trainable_params(model),
        "paper_table_params_m": PAPER_PARAMS_M.get(v.name),
        "macs_paper_g": round(report.macs_paper / 1e9, 6),
        "macs_g": round(report.macs / 1e9, 6),
        "macs_conv_linear_g": round(sum(r.macs for r in report.layers if r.kind != "AttentionMatmul") / 1e9, 6),
        "paper_table_macs_g": paper_macs,
    }
    if layers:
        out["layers"] = [{"name": r.name, "kind": r.kind, "output_shape": list(r.output_shape), "params": r.params,
                          "macs_paper": r.macs_paper, "macs": r.macs} for r in report.layers]
    return out
