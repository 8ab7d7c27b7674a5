// Recognition playground (researcher dashboard).

import { h } from "../../dom";

export async function mount(root: HTMLElement, _args: string[]): Promise<(() => void) | void> {
  root.replaceChildren(h("section", { "data-testid": "page-recognize" }, h("h1", {}, "Recognition playground")));
}
