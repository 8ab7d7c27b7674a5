// Object models (researcher dashboard).

import { h } from "../../dom";

export async function mount(root: HTMLElement, _args: string[]): Promise<(() => void) | void> {
  root.replaceChildren(h("section", { "data-testid": "page-models" }, h("h1", {}, "Object models")));
}
