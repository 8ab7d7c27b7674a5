// Label curation (researcher dashboard).

import { h } from "../../dom";

export async function mount(root: HTMLElement, _args: string[]): Promise<(() => void) | void> {
  root.replaceChildren(h("section", { "data-testid": "page-labels" }, h("h1", {}, "Label curation")));
}
