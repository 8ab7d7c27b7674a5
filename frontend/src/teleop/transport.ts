// The browser's own WebSocket as roslibjs' transport. roslibjs would pick the same thing, but through a
// lazily loaded chunk: one more round trip between "begin" and the first camera frame.

import { AbstractTransport, type ITransport, type RosbridgeMessage } from "roslib";

class BrowserWebSocketTransport extends AbstractTransport {
  constructor(private readonly socket: WebSocket) {
    super();
    socket.onopen = (event) => this.emit("open", event);
    socket.onclose = (event) => this.emit("close", event);
    socket.onerror = (event) => this.emit("error", event);
    socket.onmessage = (event) => this.handleRawMessage(event.data);
  }

  send(message: RosbridgeMessage): void {
    this.socket.send(JSON.stringify(message));
  }

  close(): void {
    this.socket.close();
  }

  isConnecting(): boolean {
    return this.socket.readyState === WebSocket.CONNECTING;
  }

  isOpen(): boolean {
    return this.socket.readyState === WebSocket.OPEN;
  }

  isClosing(): boolean {
    return this.socket.readyState === WebSocket.CLOSING;
  }

  isClosed(): boolean {
    return this.socket.readyState === WebSocket.CLOSED;
  }
}

export async function browserTransport(url: string): Promise<ITransport> {
  return new BrowserWebSocketTransport(new WebSocket(url));
}
