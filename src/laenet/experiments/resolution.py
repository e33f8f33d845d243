"""Fig. 4 (right): accuracy, decoding speed and payload of LLaVA-HR per input resolution (the profile)."""

from __future__ import annotations

import numpy as np

from laenet.experiments.common import Comparison, Context, ExperimentResult, figure, save_figure, write_csv
from laenet.model.vlm import load_profile

NAME = "resolution"
TITLE = "Resolution-aware VLM profile (Fig. 4, right)"
PROFILE = "llava-hr-paper"
MIB = 2.0**20


def run(ctx: Context) -> ExperimentResult:
    profile = load_profile(PROFILE)
    payload_mib = profile.payload_bytes / MIB
    rows = [
        {
            "side_px": int(s),
            "accuracy": float(a),
            "tokens_per_s": float(v),
            "payload_mib": float(d),
            "processing_s_10_tokens": float(10.0 / v),
        }
        for s, a, v, d in zip(profile.side, profile.accuracy, profile.tokens_per_s, payload_mib)
    ]

    fig, ax = figure("single", 2.4)
    x = np.arange(profile.num_resolutions)
    bars = ax.bar(x, 100 * profile.accuracy, color="#1f77b4", width=0.55, label="TextVQA accuracy")
    for bar, d, a in zip(bars, payload_mib, profile.accuracy):
        ax.text(
            bar.get_x() + bar.get_width() / 2,
            bar.get_height() / 2,
            f"{100 * a:.1f} %\n{d:.2f} MiB",
            ha="center",
            va="center",
            fontsize=6,
            color="white",
        )
    ax.set_ylim(0, 100)  # from 0: the bars' heights compare as the accuracies do
    ax.set_xticks(x, [f"{int(s)}" for s in profile.side])
    ax.set_xlabel("Input resolution (px per side)")
    ax.set_ylabel("Accuracy (%)", color="#1f77b4")
    twin = ax.twinx()
    twin.plot(x, profile.tokens_per_s, color="#d62728", marker="o", ms=3, label="decoding speed")
    twin.set_ylabel("Speed (tokens/s)", color="#d62728")
    twin.set_ylim(0, 30)
    lines = ax.get_legend_handles_labels(), twin.get_legend_handles_labels()
    ax.legend(
        lines[0][0] + lines[1][0],
        lines[0][1] + lines[1][1],
        loc="upper center",
        ncol=2,
        bbox_to_anchor=(0.5, 1.2),
        frameon=False,
    )
    result = ExperimentResult(
        NAME,
        TITLE,
        figures=[save_figure(fig, ctx.out, f"{NAME}/fig4_resolution")],
        csvs=[write_csv(ctx.out, f"{NAME}/profile.csv", rows)],
    )
    setting = (
        f"profile '{PROFILE}' (docs/model.md#24-vlm-inference-iii-d); payload 3 bytes per pixel (raw RGB), "
        "labels inside the bars"
    )
    first, last = rows[0], rows[-1]
    result.comparisons += [
        Comparison(
            "accuracy 384 px → 1536 px",
            "59.63 % → 67.96 %",
            f"{100 * first['accuracy']:.2f} % → {100 * last['accuracy']:.2f} %",
            setting,
            value=True,
            tolerance="same table",
        ),
        Comparison(
            "speed 384 px → 1536 px",
            "23.8 → 12.6 tokens/s",
            f"{first['tokens_per_s']:.1f} → {last['tokens_per_s']:.1f} tokens/s",
            setting,
            value=True,
            tolerance="same table",
        ),
        Comparison(
            "input size 384 px → 1536 px",
            "0.42 MB → 6.74 MB",
            f"{first['payload_mib']:.2f} MiB → {last['payload_mib']:.2f} MiB",
            setting,
            value=True,
            tolerance="0.01 MB (rounding)",
            note="3·1536² B = 6.75 MiB exactly; the paper's 6.74 is that number truncated",
        ),
    ]
    result.tables.append(
        {
            "title": "Profile",
            "columns": ["side (px)", "accuracy", "tokens/s", "payload (MiB)", "T_proc for 10 tokens (s)"],
            "rows": [
                [
                    str(r["side_px"]),
                    f"{r['accuracy']:.4f}",
                    f"{r['tokens_per_s']:.1f}",
                    f"{r['payload_mib']:.2f}",
                    f"{r['processing_s_10_tokens']:.3f}",
                ]
                for r in rows
            ],
        }
    )
    result.settings = {"profile": PROFILE, "resources": "not applicable (the VLM profile involves no (r, P))"}
    return result
