"""Figure functions taking the experiments' xarray data. No physics here."""

from __future__ import annotations

from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np
import xarray as xr

from aocompanion.paper import controllers as registry


def _style(name: str) -> dict:
    """Colour, label and line style of a controller: the registry's (aocompanion.paper.controllers)."""
    return registry.style(name)


def rms_timeseries(ds: xr.Dataset, ax=None, title: str = "", switch_frame: int | None = None,
                   vlines=None, log: bool = False, vline_label: str = "wind change"):
    """Residual RMS (nm) vs frame per controller, K Strehl in the legend, which sits outside
    the data (right); mean over ``sim`` if present. The switch to the predictors is a labelled
    dotted line, ``vlines`` dashed ones labelled ``vline_label``."""
    ax = ax or plt.subplots(figsize=(9.5, 3.6))[1]
    rms = ds["rms_nm"]
    if "sim" in rms.dims:
        rms = rms.mean("sim")
    for name in ds.controller.values:
        s = ds["strehl_k"].sel(controller=name)
        s = float(s.mean())
        st = _style(str(name))
        st["label"] = f"{st['label']}  (K Strehl {100 * s:.1f} %)"
        ax.plot(ds["frame"].values, rms.sel(controller=name).values, lw=1.1, **st)
    sf = switch_frame if switch_frame is not None else ds.attrs.get("switch_frame")
    if sf is not None:
        ax.axvline(int(sf), color="k", ls=":", lw=1, label=f"predictors take over (frame {int(sf)})")
    for i, v in enumerate(vlines or []):
        ax.axvline(v, color="0.6", ls="--", lw=0.8, label=vline_label if i == 0 else None)
    ax.set_xlabel("frame (1.25 ms)")
    ax.set_ylabel("residual RMS wavefront error [nm]")
    if log:
        ax.set_yscale("log")
    else:
        top = float(rms.isel(frame=slice(int(sf or 0), None)).max()) if sf is not None else float(rms.max())
        ax.set_ylim(0, 1.3 * top)
    ax.set_title(title)
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0), frameon=False)
    ax.grid(alpha=0.3)
    return ax


def rms_by_magnitude(ds: xr.Dataset, title: str = "magnitude {magnitude:g}", vlines=None,
                     side_by_side: bool = False):
    """One ``rms_timeseries`` panel per value of ``ds.magnitude``, stacked (sharing the frame
    axis) or side by side, each with its legend (its K Strehl values) to its right; ``title``
    is formatted with ``magnitude``. Returns the figure."""
    n = ds.sizes["magnitude"]
    if side_by_side:
        fig, axes = plt.subplots(1, n, figsize=(9.5 * n, 3.9), squeeze=False)
    else:
        fig, axes = plt.subplots(n, 1, figsize=(9.5, 3.25 * n), sharex=True, squeeze=False)
    for ax, mag in zip(axes.ravel(), ds.magnitude.values):
        rms_timeseries(ds.sel(magnitude=mag), ax=ax, title=title.format(magnitude=float(mag)), vlines=vlines)
    fig.tight_layout()
    return fig


# markers cycle within a family, so that series of one colour family stay apart in greyscale too
MARKERS = ("o", "s", "D", "^", "v", "P", "X", "<", ">")


def grouped_legend(ax, names, fontsize: int = 7) -> None:
    """The legend outside the axes (right), its entries grouped by family (classical, linear,
    networks, references) under a heading each, in the registry's order."""
    handles, labels = ax.get_legend_handles_labels()
    by_label = dict(zip(labels, handles))
    out_h, out_l = [], []
    for fam in registry.FAMILIES:
        members = [n for n in names
                   if registry.REGISTRY.get(str(n)) is not None and registry.REGISTRY[str(n)].family == fam]
        members = [registry.label(str(n)) for n in members if registry.label(str(n)) in by_label]
        if not members:
            continue
        out_h.append(plt.Line2D([], [], ls="none"))
        out_l.append({"classical": "classical", "linear": "linear predictors", "network": "networks",
                      "reference": "references"}[fam])
        out_h += [by_label.pop(m) for m in members]
        out_l += members
    out_h += list(by_label.values())  # unregistered names, and the shading / lines
    out_l += list(by_label)
    leg = ax.legend(out_h, out_l, fontsize=fontsize, loc="upper left", bbox_to_anchor=(1.01, 1.0), frameon=False)
    for text, h in zip(leg.get_texts(), out_h):
        if isinstance(h, plt.Line2D) and h.get_linestyle() == "None" and not h.get_label().strip("_"):
            text.set_fontweight("bold")


def strehl_vs(ds: xr.Dataset, x: str, ax=None, title: str = "", shade=None, xlabel: str | None = None,
              vline=None, percent: bool = True, legend: bool = True):
    """Mean K Strehl ± standard deviation over ``sim`` vs coordinate ``x`` per controller, the
    number of simulations a point in the title, the legend outside the data grouped by family
    (:func:`grouped_legend`; ``legend=False`` leaves it to the caller). ``shade`` = (lo, hi)
    marks a range (the training range) in grey."""
    ax = ax or plt.subplots(figsize=(7.5, 3.8))[1]
    s = ds["strehl_k"] * (100 if percent else 1)
    xs = ds[x].values
    seen: dict[str, int] = {}
    for name in ds.controller.values:
        v = s.sel(controller=name)
        m = v.mean("sim").values if "sim" in v.dims else v.values
        e = v.std("sim").values if "sim" in v.dims and v.sizes["sim"] > 1 else None
        st = _style(str(name))
        entry = registry.REGISTRY.get(str(name))
        fam = entry.family if entry is not None else "other"
        marker = MARKERS[seen.get(fam, 0) % len(MARKERS)]
        seen[fam] = seen.get(fam, 0) + 1
        ax.plot(xs, m, marker=marker, ms=3.5, **st)
        if e is not None:
            ax.fill_between(xs, m - e, m + e, color=st["color"], alpha=0.10, lw=0)
    if shade is not None:
        ax.axvspan(*shade, color="0.85", zorder=0, label="training range")
    if vline is not None:
        ax.axvline(vline, color="0.5", ls="--", lw=1, label="training value")
    ax.set_xlabel(xlabel or x)
    ax.set_ylabel("K-band Strehl [%]" if percent else "K-band Strehl")
    n = ds.sizes.get("sim")
    ax.set_title(f"{title} ({n} simulation{'s' if n != 1 else ''} a point)" if title and n else title, fontsize=9)
    ax.grid(alpha=0.3)
    if legend:
        grouped_legend(ax, ds.controller.values)
    return ax


def psd_maps(ds: xr.Dataset, magnitude: float, controllers=("integrator", "dense", "lstm")):
    """Per wind direction: log10 PSD maps of each controller, then the ratio maps
    classical/dense, classical/LSTM, dense/LSTM, cropped to the control radius 1/(2d).

    Each map marks the wind direction (the arrow: where the screens move, every layer's wind
    along it) and the control radius (dashed circle, |f| = 1/(2d)). The colour bars state the
    PSD's normalisation (``ds.psd``'s units) and which side is better: on a PSD map, darker is
    less residual; on a ratio map a/b, red is where b leaves less residual than a."""
    ctrls = [c for c in controllers if c in ds.controller.values]
    pairs = [(a, b) for a, b in (("integrator", "dense"), ("integrator", "lstm"), ("dense", "lstm"))
             if a in ctrls and b in ctrls]
    dirs = ds.direction_deg.values
    ncol = len(ctrls) + len(pairs)
    fig, axes = plt.subplots(len(dirs), ncol, figsize=(2.7 * ncol, 2.6 * len(dirs)), squeeze=False)
    p = ds["psd"].sel(magnitude=magnitude)
    fx, fy = ds.fx.values, ds.fy.values
    ext = [fx[0], fx[-1], fy[0], fy[-1]]
    radius = float(min(np.abs(fx).max(), np.abs(fy).max()))  # the maps are cropped to 1/(2d)
    units = ds["psd"].attrs.get("units", "arbitrary units")
    lo = float(np.log10(p.where(p > 0).quantile(0.01)))
    hi = float(np.log10(p.max()))

    def mark(ax, direction_deg):
        th = np.deg2rad(direction_deg)
        ax.annotate("", xy=(0.75 * radius * np.cos(th), 0.75 * radius * np.sin(th)), xytext=(0, 0),
                    arrowprops=dict(arrowstyle="->", color="cyan", lw=1.2))
        ax.add_patch(plt.Circle((0, 0), radius, fill=False, ls="--", lw=0.7, color="0.85"))

    for i, d in enumerate(dirs):
        for j, c in enumerate(ctrls):
            im = axes[i, j].imshow(np.log10(p.sel(direction_deg=d, controller=c).values + 1e-30), origin="lower",
                                   extent=ext, vmin=lo, vmax=hi, cmap="magma")
            axes[i, j].set_title(f"{registry.label(c)}\nwind {d:g}°", fontsize=7)
            mark(axes[i, j], d)
        cb = fig.colorbar(im, ax=axes[i, len(ctrls) - 1], fraction=0.046)
        cb.set_label(f"log10 PSD [{units}]\ndarker: less residual", fontsize=6)
        for k, (a, b) in enumerate(pairs):
            r = p.sel(direction_deg=d, controller=a).values / p.sel(direction_deg=d, controller=b).values
            ax = axes[i, len(ctrls) + k]
            im2 = ax.imshow(np.log10(r), origin="lower", extent=ext, cmap="RdBu_r", vmin=-1, vmax=1)
            ax.set_title(f"{registry.label(a)} / {registry.label(b)}\nwind {d:g}°", fontsize=7)
            mark(ax, d)
        if pairs:
            cb2 = fig.colorbar(im2, ax=axes[i, -1], fraction=0.046)
            cb2.set_label("log10 ratio a / b\nred: b leaves less", fontsize=6)
    for ax in axes.flat:
        ax.set_xlabel("fx [1/m]", fontsize=7)
        ax.set_ylabel("fy [1/m]", fontsize=7)
        ax.tick_params(labelsize=6)
    fig.suptitle(f"Residual phase PSD at K, NGS magnitude {magnitude:g}; arrow: wind direction, dashed: control "
                 f"radius 1/(2d)", fontsize=9)
    fig.tight_layout()
    return fig


def save(fig, path) -> Path:
    """PNG without a timestamp so reruns are byte-comparable."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=130, bbox_inches="tight", metadata={"Software": None})
    return path


def show(fig, path, caption: str) -> Path:
    """Save ``fig`` to ``path`` (:func:`save`) and show it inline in a notebook with its
    caption: the saved PNG as an image output and the caption as Markdown below it, whatever
    matplotlib backend the kernel runs (``make`` runs them under Agg, which shows nothing), so
    an executed notebook carries every figure it made. Closes the figure."""
    from IPython.display import Image, Markdown, display  # a notebook's dependency, not the package's

    if not caption or not caption.strip():
        raise ValueError("caption must say what the figure shows")
    path = save(fig, path)
    plt.close(fig)
    display(Image(data=path.read_bytes(), format="png"))
    display(Markdown(f"**Figure.** {caption.strip()}"))
    return path


TERM_COLORS = {"fitting": "#7f7f7f", "reconstruction": "#c7c7c7", "temporal": "#ff7f0e",
               "measurement": "#9467bd", "noise": "#d62728"}


def error_budget_bars(terms: xr.Dataset, magnitude_at: float = 8.0, wind_at: float = 1.0, fractions=None):
    """Stacked bars of the budget terms (mean over ``sim``, nm²): per magnitude at wind
    multiplier ``wind_at``, and per wind multiplier at magnitude ``magnitude_at``; with
    ``fractions`` (controller, magnitude, wind_multiplier) a third panel of the removable
    fraction each controller removes, per magnitude at ``wind_at``."""
    mean = terms.var_nm2.mean("sim")
    n_panels = 3 if fractions is not None else 2
    fig, axes = plt.subplots(1, n_panels, figsize=(4.2 * n_panels, 3.6))
    for ax, (dim, sel, label) in zip(axes, (("magnitude", {"wind_multiplier": wind_at}, "NGS R magnitude"),
                                            ("wind_multiplier", {"magnitude": magnitude_at}, "wind multiplier"))):
        part = mean.sel(sel)
        x = np.arange(part.sizes[dim])
        bottom = np.zeros(len(x))
        for term in part.term.values:
            h = part.sel(term=term).values
            ax.bar(x, h, bottom=bottom, color=TERM_COLORS.get(str(term)), label=str(term), width=0.7)
            bottom += h
        ax.set_xticks(x, [f"{v:g}" for v in part[dim].values])
        ax.set_xlabel(label)
        ax.set_ylabel("residual variance (nm²)")
        other = ", ".join(f"{k.replace('_', ' ')} {v:g}" for k, v in sel.items())
        ax.set_title(f"error budget, {other}", fontsize=9)
    axes[0].legend(fontsize=7, loc="upper left")
    if fractions is not None:
        ax = axes[2]
        f = fractions.sel(wind_multiplier=wind_at)
        for c in f.controller.values:
            ax.plot(f.magnitude, f.sel(controller=c), "o-", **{**_style(str(c)), "ls": "-"})
        ax.axhline(0, color="grey", lw=0.8, ls=":")
        ax.set_xlabel("NGS R magnitude")
        ax.set_ylabel("fraction of the removable part removed")
        ax.set_title(f"above the fitting term, wind multiplier {wind_at:g}", fontsize=9)
        ax.legend(fontsize=6)
    fig.tight_layout()
    return fig


def training_curves(ds: xr.Dataset, title: str = ""):
    """One panel per quantity of :func:`aocompanion.paper.experiments.training_curves`: the L1
    loss (training solid, validation dashed) and, where the runs logged it, the validation
    mirror error in nm; one colour per network (the registry's), linear axes, lower is better.
    Returns the figure."""
    panels = [("L1 (normalised slope units)", ("train_l1", "val_l1"))]
    if "val_mirror_nm" in ds and bool(np.isfinite(ds.val_mirror_nm.values).any()):
        panels.append(("validation mirror error [nm RMS]", ("val_mirror_nm",)))
    fig, axes = plt.subplots(1, len(panels), figsize=(6.2 * len(panels), 3.8), squeeze=False)
    for ax, (ylabel, variables) in zip(axes[0], panels):
        for name in ds.model.values:
            st = _style(str(name))
            for var in variables:
                y = ds[var].sel(model=name)
                ok = np.isfinite(y.values)
                if not ok.any():
                    continue
                ls = "--" if var.startswith("val") and len(variables) > 1 else "-"
                ax.plot(ds.epoch.values[ok], y.values[ok], color=st["color"], ls=ls, marker="o", ms=3, lw=1.2,
                        label=st["label"] if var == variables[0] else None)
        ax.set(xlabel="epoch", ylabel=ylabel)
        ax.grid(alpha=0.3)
    if len(panels[0][1]) > 1:  # say which line style is which split
        axes[0][0].plot([], [], color="0.4", ls="-", label="training")
        axes[0][0].plot([], [], color="0.4", ls="--", label="validation")
    handles, labels = axes[0][0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="center left", bbox_to_anchor=(1.0, 0.5), fontsize=8, frameon=False)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    return fig
