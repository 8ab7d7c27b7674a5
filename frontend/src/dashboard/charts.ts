// The dashboard's charts (ECharts, only the parts used, so the chunk stays small). Crowd-written strings
// (labels, object names) reach ECharts' HTML tooltips: every tooltip here is built by our own formatter from
// escaped text, and axis labels are drawn on the canvas (text, never markup) and shortened.

import { BarChart, HeatmapChart, LineChart } from "echarts/charts";
import {
  GridComponent, LegendComponent, MarkAreaComponent, MarkLineComponent, TitleComponent, TooltipComponent,
  VisualMapComponent,
} from "echarts/components";
import * as echarts from "echarts/core";
import { CanvasRenderer } from "echarts/renderers";

echarts.use([BarChart, HeatmapChart, LineChart, GridComponent, LegendComponent, MarkAreaComponent, MarkLineComponent,
  TitleComponent, TooltipComponent, VisualMapComponent, CanvasRenderer]);

const ESCAPES: Record<string, string> = { "&": "&amp;", "<": "&lt;", ">": "&gt;", '"': "&quot;", "'": "&#39;", "`": "&#96;" };

/** HTML-escape text for an ECharts tooltip (the only place ECharts renders markup). */
export function escapeHtml(text: unknown): string {
  return String(text ?? "").replace(/[&<>"'`]/g, (c) => ESCAPES[c]);
}

/** Shorten a label for an axis; the full text is in the tooltip. */
export function shorten(text: string, max = 18): string {
  return text.length > max ? `${text.slice(0, max - 1)}…` : text;
}

/** A chart in `host`; `dispose()` releases it and its resize listener. */
export interface Chart {
  element: HTMLElement;
  dispose(): void;
}

function makeChart(host: HTMLElement, testid: string, height: number, option: echarts.EChartsCoreOption): Chart {
  const element = document.createElement("div");
  element.dataset.testid = testid;
  element.className = "chart";
  element.style.cssText = `width:100%;height:${height}px`;
  host.append(element);
  const chart = echarts.init(element, undefined, { renderer: "canvas" });
  chart.setOption(option);
  const resize = (): void => chart.resize();
  window.addEventListener("resize", resize);
  return {
    element,
    dispose() {
      window.removeEventListener("resize", resize);
      chart.dispose();
      element.remove();
    },
  };
}

const TOOLTIP_BASE = { confine: true, renderMode: "html" as const, appendToBody: false };

type Params = { seriesName?: string; name?: string; value?: unknown; data?: unknown; marker?: string; dataIndex?: number };

/** Finger forces over the grasp: one line per finger, time in seconds against force. */
export function forceChart(host: HTMLElement, forces: Record<string, number[][]>, unit = "N"): Chart {
  const fingers = Object.keys(forces);
  return makeChart(host, "force-chart", 260, {
    animation: false,
    grid: { left: 50, right: 16, top: 34, bottom: 40 },
    legend: { data: fingers, top: 4, formatter: (name: string) => shorten(name, 24) },
    tooltip: {
      ...TOOLTIP_BASE,
      trigger: "axis",
      formatter: (items: Params[]) => items.map((p) => {
        const [t, f] = p.value as number[];
        return `${escapeHtml(p.seriesName)}: ${Number(f).toFixed(2)} ${escapeHtml(unit)} at ${Number(t).toFixed(2)} s`;
      }).join("<br>"),
    },
    xAxis: { type: "value", name: "time (s)", nameLocation: "middle", nameGap: 26, min: "dataMin", max: "dataMax" },
    yAxis: { type: "value", name: `force (${unit})`, axisLine: { onZero: false } },
    series: fingers.map((finger) => ({ name: finger, type: "line", showSymbol: false, data: forces[finger] })),
  });
}

/** Accuracy per evaluation iteration as bars, the mean as a line and mean ± std as a band. */
export function accuracyChart(host: HTMLElement, accuracies: number[], mean: number, std: number): Chart {
  const pct = (v: number): number => Math.round(v * 1000) / 10;
  return makeChart(host, "accuracy-chart", 260, {
    animation: false,
    grid: { left: 50, right: 90, top: 24, bottom: 40 },
    tooltip: {
      ...TOOLTIP_BASE,
      trigger: "item",
      formatter: (p: Params) => `iteration ${escapeHtml(p.name)}: ${escapeHtml(p.value)}%`,
    },
    xAxis: { type: "category", name: "iteration", nameLocation: "middle", nameGap: 26, data: accuracies.map((_, i) => String(i + 1)) },
    yAxis: { type: "value", name: "accuracy (%)", min: 0, max: 100 },
    series: [{
      type: "bar", name: "accuracy", data: accuracies.map(pct), itemStyle: { color: "#3b6fd8" }, barMaxWidth: 48,
      markLine: {
        symbol: "none", silent: true, data: [{ yAxis: pct(mean), name: "mean" }],
        label: { formatter: `mean ${pct(mean)}%`, position: "end" }, lineStyle: { color: "#222" },
      },
      markArea: {
        silent: true, itemStyle: { color: "rgba(59,111,216,0.12)" },
        data: [[{ yAxis: pct(Math.max(0, mean - std)) }, { yAxis: pct(Math.min(1, mean + std)) }]],
      },
    }],
  });
}

/** The confusion matrix as a heatmap: rows the actual object, columns what it was recognised as. */
export function confusionChart(host: HTMLElement, labels: string[], predicted: string[], matrix: number[][]): Chart {
  const cells: [number, number, number][] = [];
  let max = 1;
  matrix.forEach((row, i) => row.forEach((n, j) => {
    cells.push([j, i, n]);
    max = Math.max(max, n);
  }));
  const height = Math.max(320, 150 + 40 * labels.length);
  return makeChart(host, "confusion-chart", height, {
    animation: false,
    grid: { left: 130, right: 80, top: 20, bottom: 110 },
    tooltip: {
      ...TOOLTIP_BASE,
      trigger: "item",
      formatter: (p: Params) => {
        const [j, i, n] = p.value as number[];
        return `actual: ${escapeHtml(labels[i])}<br>recognised as: ${escapeHtml(predicted[j])}<br>${n} test view${n === 1 ? "" : "s"}`;
      },
    },
    xAxis: {
      type: "category", data: predicted, name: "recognised as", nameLocation: "middle", nameGap: 90,
      axisLabel: { rotate: 40, interval: 0, formatter: (v: string) => shorten(v) }, splitArea: { show: true },
    },
    yAxis: {
      type: "category", data: labels, name: "actual", inverse: true,
      axisLabel: { interval: 0, formatter: (v: string) => shorten(v) }, splitArea: { show: true },
    },
    visualMap: { min: 0, max, calculable: true, orient: "vertical", right: 0, top: "middle", inRange: { color: ["#f4f7fd", "#2b59c3"] } },
    series: [{ type: "heatmap", data: cells, label: { show: true, formatter: (p: Params) => String((p.value as number[])[2] || "") } }],
  });
}

/** Per object, the share of its records whose normalised label is the most common one. */
export function agreementChart(host: HTMLElement, rows: { name: string; agreement: number; records: number }[]): Chart {
  return makeChart(host, "agreement-chart", Math.max(160, 50 + 26 * rows.length), {
    animation: false,
    grid: { left: 140, right: 30, top: 10, bottom: 30 },
    tooltip: {
      ...TOOLTIP_BASE,
      trigger: "item",
      formatter: (p: Params) => {
        const row = rows[p.dataIndex ?? 0];
        return `${escapeHtml(row.name)}<br>${Math.round(row.agreement * 100)}% agree over ${row.records} record${row.records === 1 ? "" : "s"}`;
      },
    },
    xAxis: { type: "value", min: 0, max: 100, name: "agreement (%)" },
    yAxis: { type: "category", inverse: true, data: rows.map((r) => r.name), axisLabel: { formatter: (v: string) => shorten(v) } },
    series: [{ type: "bar", data: rows.map((r) => Math.round(r.agreement * 100)), itemStyle: { color: "#36a36b" }, barMaxWidth: 22 }],
  });
}

/** Rates as horizontal bars in percent (a missing rate is drawn as no bar and said so in its tooltip). */
export function ratesChart(host: HTMLElement, rows: { name: string; value: number | null }[]): Chart {
  return makeChart(host, "rates-chart", Math.max(160, 50 + 30 * rows.length), {
    animation: false,
    grid: { left: 170, right: 50, top: 10, bottom: 30 },
    tooltip: {
      ...TOOLTIP_BASE,
      trigger: "item",
      formatter: (p: Params) => {
        const row = rows[p.dataIndex ?? 0];
        return `${escapeHtml(row.name)}: ${row.value === null ? "no data yet" : `${(row.value * 100).toFixed(1)}%`}`;
      },
    },
    xAxis: { type: "value", min: 0, max: 100, name: "%" },
    yAxis: { type: "category", inverse: true, data: rows.map((r) => r.name), axisLabel: { formatter: (v: string) => shorten(v, 26) } },
    series: [{
      type: "bar", barMaxWidth: 22, itemStyle: { color: "#3b6fd8" },
      data: rows.map((r) => (r.value === null ? null : Math.round(r.value * 1000) / 10)),
      label: { show: true, position: "right", formatter: (p: Params) => (typeof p.value === "number" ? `${p.value.toFixed(1)}%` : "") },
    }],
  });
}

/** Per object, labellers' agreement before curation (raw text) and after (curated), side by side, and its models. */
export function objectAgreementChart(host: HTMLElement,
  rows: { name: string; before: number | null; after: number | null; models: number; records: number }[]): Chart {
  const pctOf = (v: number | null): number | null => (v === null ? null : Math.round(v * 1000) / 10);
  return makeChart(host, "object-agreement-chart", Math.max(180, 70 + 44 * rows.length), {
    animation: false,
    grid: { left: 140, right: 30, top: 34, bottom: 30 },
    legend: { data: ["before curation (raw text)", "after curation"], top: 4 },
    tooltip: {
      ...TOOLTIP_BASE,
      trigger: "item",
      formatter: (p: Params) => {
        const row = rows[p.dataIndex ?? 0];
        return `${escapeHtml(row.name)}<br>${row.records} record${row.records === 1 ? "" : "s"}, ${row.models} model${row.models === 1 ? "" : "s"}`
          + `<br>agreement before: ${escapeHtml(pctOf(row.before) ?? "–")}%<br>after: ${escapeHtml(pctOf(row.after) ?? "–")}%`;
      },
    },
    xAxis: { type: "value", min: 0, max: 100, name: "agreement (%)" },
    yAxis: { type: "category", inverse: true, data: rows.map((r) => r.name), axisLabel: { formatter: (v: string) => shorten(v) } },
    series: [
      { name: "before curation (raw text)", type: "bar", barMaxWidth: 16, itemStyle: { color: "#f0b429" }, data: rows.map((r) => pctOf(r.before)) },
      { name: "after curation", type: "bar", barMaxWidth: 16, itemStyle: { color: "#36a36b" }, data: rows.map((r) => pctOf(r.after)) },
    ],
  });
}
