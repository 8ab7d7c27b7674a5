// Who is logged in, shared by the pages (the cookie is the real credential).

import type { User } from "./api";

let current: User | null = null;

export const account = {
  get user(): User | null {
    return current;
  },
  set(user: User | null): void {
    current = user;
  },
};
