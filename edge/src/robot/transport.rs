//! Byte transports to the MCU behind one trait: USB serial (`tokio-serial`), Linux
//! I2C (`i2cdev`), and an in-process channel for tests and the simulator. A
//! [`Connector`] opens a fresh transport, so the link can reconnect when the device
//! goes away.
//!
//! Transports move bytes only; framing is `mcu`'s. **Invariant:** [`Transport::recv`]
//! is cancel-safe (the link `select!`s on it), and a device that is gone is an error,
//! never a silent zero-length read.

use std::future::Future;
use std::io;
use std::path::PathBuf;
use std::pin::Pin;
use std::sync::{Arc, Mutex};
use std::time::Duration;

use tokio::io::{AsyncRead, AsyncReadExt, AsyncWrite, AsyncWriteExt, DuplexStream};
use tokio::sync::mpsc;
use tokio::task::JoinHandle;

/// A boxed future, so transports can be trait objects chosen at run time.
pub type BoxFuture<'a, T> = Pin<Box<dyn Future<Output = T> + Send + 'a>>;

/// Why a transport failed. All of them mean "reconnect".
#[derive(Debug, thiserror::Error)]
pub enum TransportError {
    #[error("cannot open {device}: {source}")]
    Open { device: String, source: io::Error },
    #[error("{device} closed")]
    Closed { device: String },
    #[error("i/o on {device}: {source}")]
    Io { device: String, source: io::Error },
}

/// A bidirectional byte stream to the MCU.
pub trait Transport: Send {
    /// Writes all of `bytes` (whole frames) and flushes.
    fn send<'a>(&'a mut self, bytes: &'a [u8]) -> BoxFuture<'a, Result<(), TransportError>>;
    /// Waits for bytes, copies them into `buf` and returns how many (at least one).
    /// Cancel-safe: dropping the future loses no bytes.
    fn recv<'a>(&'a mut self, buf: &'a mut [u8]) -> BoxFuture<'a, Result<usize, TransportError>>;
    /// The device, for logs and errors (`/dev/ttyACM0`, `i2c:/dev/i2c-1@0x42`).
    fn device(&self) -> &str;
}

/// Opens transports; called again after the device went away.
pub trait Connector: Send + Sync {
    fn connect(&self) -> BoxFuture<'_, Result<Box<dyn Transport>, TransportError>>;
    fn device(&self) -> String;
}

// ---------------------------------------------------------------------------
// Any async byte stream: serial ports, pty masters, in-process duplex pipes

/// A transport over any tokio byte stream.
pub struct StreamTransport<S> {
    stream: S,
    device: String,
}

impl<S: AsyncRead + AsyncWrite + Unpin + Send> StreamTransport<S> {
    pub fn new(stream: S, device: impl Into<String>) -> StreamTransport<S> {
        StreamTransport {
            stream,
            device: device.into(),
        }
    }

    pub fn into_inner(self) -> S {
        self.stream
    }
}

fn io_error(device: &str, source: io::Error) -> TransportError {
    match source.kind() {
        io::ErrorKind::BrokenPipe
        | io::ErrorKind::UnexpectedEof
        | io::ErrorKind::ConnectionReset => TransportError::Closed {
            device: device.to_string(),
        },
        _ => TransportError::Io {
            device: device.to_string(),
            source,
        },
    }
}

impl<S: AsyncRead + AsyncWrite + Unpin + Send> Transport for StreamTransport<S> {
    fn send<'a>(&'a mut self, bytes: &'a [u8]) -> BoxFuture<'a, Result<(), TransportError>> {
        Box::pin(async move {
            self.stream
                .write_all(bytes)
                .await
                .map_err(|e| io_error(&self.device, e))?;
            self.stream
                .flush()
                .await
                .map_err(|e| io_error(&self.device, e))
        })
    }

    fn recv<'a>(&'a mut self, buf: &'a mut [u8]) -> BoxFuture<'a, Result<usize, TransportError>> {
        Box::pin(async move {
            // AsyncReadExt::read is cancel-safe: no bytes are taken unless it returns.
            match self.stream.read(buf).await {
                Ok(0) => Err(TransportError::Closed {
                    device: self.device.clone(),
                }),
                Ok(n) => Ok(n),
                Err(e) => Err(io_error(&self.device, e)),
            }
        })
    }

    fn device(&self) -> &str {
        &self.device
    }
}

/// Default capacity of an in-process channel, bytes each way (a few dozen frames).
pub const CHANNEL_CAPACITY: usize = 4096;

/// Two connected in-process transports (the Pi's end and the MCU's end): real bytes
/// through a tokio duplex pipe; dropping one end closes the other.
pub fn channel_pair(name: &str) -> (StreamTransport<DuplexStream>, StreamTransport<DuplexStream>) {
    let (pi, mcu) = tokio::io::duplex(CHANNEL_CAPACITY);
    (
        StreamTransport::new(pi, format!("channel:{name}/pi")),
        StreamTransport::new(mcu, format!("channel:{name}/mcu")),
    )
}

/// A connector that hands out transports sent to it: each `connect` waits for the next
/// one. Tests and the in-process simulator use it to model a device that goes away and
/// comes back.
pub struct ChannelConnector {
    next: tokio::sync::Mutex<mpsc::Receiver<Box<dyn Transport>>>,
    name: String,
}

impl ChannelConnector {
    /// The connector and the sender that supplies its transports.
    pub fn new(name: &str) -> (ChannelConnector, mpsc::Sender<Box<dyn Transport>>) {
        let (tx, rx) = mpsc::channel(4);
        (
            ChannelConnector {
                next: tokio::sync::Mutex::new(rx),
                name: format!("channel:{name}"),
            },
            tx,
        )
    }
}

impl Connector for ChannelConnector {
    fn connect(&self) -> BoxFuture<'_, Result<Box<dyn Transport>, TransportError>> {
        Box::pin(async move {
            let mut next = self.next.lock().await;
            next.recv().await.ok_or_else(|| TransportError::Open {
                device: self.name.clone(),
                source: io::Error::new(io::ErrorKind::NotFound, "no more transports"),
            })
        })
    }

    fn device(&self) -> String {
        self.name.clone()
    }
}

// ---------------------------------------------------------------------------
// Serial

/// Default baud rate of the USB CDC link (a CDC device ignores it; a UART bridge does not).
pub const DEFAULT_BAUD: u32 = 115_200;

/// Opens a serial device (`/dev/ttyACM0`, or the pty `seatrack mcu-sim --pty` prints)
/// raw, 8N1, no flow control.
#[derive(Debug, Clone)]
pub struct SerialConnector {
    pub path: PathBuf,
    pub baud: u32,
}

impl SerialConnector {
    pub fn new(path: impl Into<PathBuf>, baud: u32) -> SerialConnector {
        SerialConnector {
            path: path.into(),
            baud,
        }
    }

    /// Opens the device now.
    pub fn open(&self) -> Result<StreamTransport<tokio_serial::SerialStream>, TransportError> {
        use tokio_serial::SerialPortBuilderExt;
        let device = self.path.display().to_string();
        let stream = tokio_serial::new(device.clone(), self.baud)
            .data_bits(tokio_serial::DataBits::Eight)
            .parity(tokio_serial::Parity::None)
            .stop_bits(tokio_serial::StopBits::One)
            .flow_control(tokio_serial::FlowControl::None)
            .open_native_async()
            .map_err(|e| TransportError::Open {
                device: device.clone(),
                source: e.into(),
            })?;
        Ok(StreamTransport::new(stream, device))
    }
}

impl Connector for SerialConnector {
    fn connect(&self) -> BoxFuture<'_, Result<Box<dyn Transport>, TransportError>> {
        Box::pin(async move { self.open().map(|t| Box::new(t) as Box<dyn Transport>) })
    }

    fn device(&self) -> String {
        self.path.display().to_string()
    }
}

// ---------------------------------------------------------------------------
// I2C

/// Bytes the Pi reads from the MCU per I2C read transaction.
pub const I2C_READ_CHUNK: usize = 32;
/// How often the Pi polls the MCU for bytes over I2C.
pub const DEFAULT_I2C_POLL: Duration = Duration::from_millis(5);

/// Opens the MCU as an I2C slave (`/dev/i2c-1`, 7-bit address). The Pi is master:
/// it writes whole COBS frames, and polls by reading fixed chunks in which the MCU
/// pads with `0x00` (empty frames) when it has nothing to say (`docs/mcu-protocol.md`).
#[derive(Debug, Clone)]
pub struct I2cConnector {
    pub bus: PathBuf,
    pub address: u16,
    pub poll_interval: Duration,
}

impl Connector for I2cConnector {
    fn connect(&self) -> BoxFuture<'_, Result<Box<dyn Transport>, TransportError>> {
        Box::pin(async move {
            let device = self.device();
            let (bus, address) = (self.bus.clone(), self.address);
            let opened = tokio::task::spawn_blocking(move || {
                i2cdev::linux::LinuxI2CDevice::new(bus, address)
            })
            .await
            .map_err(|e| TransportError::Open {
                device: device.clone(),
                source: io::Error::other(e),
            })?
            .map_err(|e| TransportError::Open {
                device: device.clone(),
                source: io::Error::other(e),
            })?;
            Ok(Box::new(I2cTransport {
                device_handle: Arc::new(Mutex::new(opened)),
                pending: None,
                leftover: Vec::new(),
                poll_interval: self.poll_interval,
                device,
            }) as Box<dyn Transport>)
        })
    }

    fn device(&self) -> String {
        format!("i2c:{}@{:#04x}", self.bus.display(), self.address)
    }
}

type I2cRead = JoinHandle<Result<[u8; I2C_READ_CHUNK], io::Error>>;

/// An open I2C link (blocking ioctls run on tokio's blocking pool).
pub struct I2cTransport {
    device_handle: Arc<Mutex<i2cdev::linux::LinuxI2CDevice>>,
    /// A read in flight; kept across cancelled `recv`s so no bytes are lost.
    pending: Option<I2cRead>,
    /// Bytes read but not yet returned (when `recv`'s buffer was smaller than a chunk).
    leftover: Vec<u8>,
    poll_interval: Duration,
    device: String,
}

fn i2c_blocking<T: Send + 'static>(
    handle: &Arc<Mutex<i2cdev::linux::LinuxI2CDevice>>,
    op: impl FnOnce(&mut i2cdev::linux::LinuxI2CDevice) -> Result<T, i2cdev::linux::LinuxI2CError>
    + Send
    + 'static,
) -> JoinHandle<Result<T, io::Error>> {
    let handle = Arc::clone(handle);
    tokio::task::spawn_blocking(move || {
        let mut dev = handle
            .lock()
            .map_err(|_| io::Error::other("i2c device lock poisoned"))?;
        op(&mut dev).map_err(io::Error::other)
    })
}

impl Transport for I2cTransport {
    fn send<'a>(&'a mut self, bytes: &'a [u8]) -> BoxFuture<'a, Result<(), TransportError>> {
        Box::pin(async move {
            use i2cdev::core::I2CDevice;
            let owned = bytes.to_vec();
            i2c_blocking(&self.device_handle, move |dev| dev.write(&owned))
                .await
                .map_err(|e| TransportError::Io {
                    device: self.device.clone(),
                    source: io::Error::other(e),
                })?
                .map_err(|e| TransportError::Io {
                    device: self.device.clone(),
                    source: e,
                })
        })
    }

    fn recv<'a>(&'a mut self, buf: &'a mut [u8]) -> BoxFuture<'a, Result<usize, TransportError>> {
        Box::pin(async move {
            use i2cdev::core::I2CDevice;
            loop {
                if !self.leftover.is_empty() {
                    let n = self.leftover.len().min(buf.len());
                    buf[..n].copy_from_slice(&self.leftover[..n]);
                    self.leftover.drain(..n);
                    return Ok(n);
                }
                if self.pending.is_none() {
                    tokio::time::sleep(self.poll_interval).await;
                    self.pending = Some(i2c_blocking(&self.device_handle, |dev| {
                        let mut chunk = [0u8; I2C_READ_CHUNK];
                        dev.read(&mut chunk).map(|()| chunk)
                    }));
                }
                let Some(pending) = self.pending.as_mut() else {
                    continue;
                };
                let joined = pending.await;
                self.pending = None;
                let chunk = joined
                    .map_err(|e| TransportError::Io {
                        device: self.device.clone(),
                        source: io::Error::other(e),
                    })?
                    .map_err(|e| TransportError::Io {
                        device: self.device.clone(),
                        source: e,
                    })?;
                // An all-padding chunk is the MCU saying nothing: poll again.
                if chunk.iter().any(|&b| b != 0) {
                    self.leftover.extend_from_slice(&chunk);
                }
            }
        })
    }

    fn device(&self) -> &str {
        &self.device
    }
}

// ---------------------------------------------------------------------------
// Choosing a transport from config (`mcu = "..."` in the edge's TOML)

/// Which MCU transport the edge's config names.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum McuSpec {
    /// The in-process simulator (`sim`).
    Sim,
    /// `serial:<device>[@baud]`, e.g. `serial:/dev/ttyACM0@115200`.
    Serial { path: PathBuf, baud: u32 },
    /// `i2c:<bus device>@<address>`, address hex (`0x42`) or decimal.
    I2c { bus: PathBuf, address: u16 },
}

/// Why an MCU transport spec was refused.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error(
    "mcu transport {spec:?}: {reason} (expected `sim`, `serial:<device>[@baud]` or `i2c:<bus>@<address>`)"
)]
pub struct McuSpecError {
    pub spec: String,
    pub reason: &'static str,
}

impl McuSpec {
    pub fn parse(spec: &str) -> Result<McuSpec, McuSpecError> {
        let error = |reason| McuSpecError {
            spec: spec.to_string(),
            reason,
        };
        if spec == "sim" {
            return Ok(McuSpec::Sim);
        }
        if let Some(rest) = spec.strip_prefix("serial:") {
            let (path, baud) = match rest.rsplit_once('@') {
                Some((path, baud)) => (
                    path,
                    baud.parse::<u32>()
                        .map_err(|_| error("baud is not a number"))?,
                ),
                None => (rest, DEFAULT_BAUD),
            };
            if path.is_empty() {
                return Err(error("no device path"));
            }
            if baud == 0 {
                return Err(error("baud must be positive"));
            }
            return Ok(McuSpec::Serial {
                path: path.into(),
                baud,
            });
        }
        if let Some(rest) = spec.strip_prefix("i2c:") {
            let (bus, address) = rest.rsplit_once('@').ok_or(error("no @address"))?;
            let address = match address
                .strip_prefix("0x")
                .or_else(|| address.strip_prefix("0X"))
            {
                Some(hex) => u16::from_str_radix(hex, 16),
                None => address.parse::<u16>(),
            }
            .map_err(|_| error("address is not a number"))?;
            if bus.is_empty() {
                return Err(error("no bus device"));
            }
            if !(0x08..=0x77).contains(&address) {
                return Err(error("7-bit address must be 0x08..0x77"));
            }
            return Ok(McuSpec::I2c {
                bus: bus.into(),
                address,
            });
        }
        Err(error("unknown transport"))
    }

    /// The connector for a hardware transport (`None` for `sim`, which the caller
    /// wires to an in-process simulator with [`channel_pair`]).
    pub fn connector(&self) -> Option<std::sync::Arc<dyn Connector>> {
        match self {
            McuSpec::Sim => None,
            McuSpec::Serial { path, baud } => Some(std::sync::Arc::new(SerialConnector::new(
                path.clone(),
                *baud,
            ))),
            McuSpec::I2c { bus, address } => Some(std::sync::Arc::new(I2cConnector {
                bus: bus.clone(),
                address: *address,
                poll_interval: DEFAULT_I2C_POLL,
            })),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn mcu_spec_table() {
        let ok = [
            ("sim", McuSpec::Sim),
            (
                "serial:/dev/ttyACM0",
                McuSpec::Serial {
                    path: "/dev/ttyACM0".into(),
                    baud: DEFAULT_BAUD,
                },
            ),
            (
                "serial:/dev/ttyUSB0@57600",
                McuSpec::Serial {
                    path: "/dev/ttyUSB0".into(),
                    baud: 57_600,
                },
            ),
            (
                "i2c:/dev/i2c-1@0x42",
                McuSpec::I2c {
                    bus: "/dev/i2c-1".into(),
                    address: 0x42,
                },
            ),
            (
                "i2c:/dev/i2c-1@66",
                McuSpec::I2c {
                    bus: "/dev/i2c-1".into(),
                    address: 66,
                },
            ),
        ];
        for (spec, expected) in ok {
            assert_eq!(McuSpec::parse(spec), Ok(expected), "{spec}");
        }
        let bad = [
            ("", "unknown transport"),
            ("usb:/dev/x", "unknown transport"),
            ("serial:", "no device path"),
            ("serial:/dev/ttyACM0@fast", "baud is not a number"),
            ("serial:/dev/ttyACM0@0", "baud must be positive"),
            ("i2c:/dev/i2c-1", "no @address"),
            ("i2c:/dev/i2c-1@0xZZ", "address is not a number"),
            ("i2c:/dev/i2c-1@0x80", "7-bit address must be 0x08..0x77"),
            ("i2c:@0x42", "no bus device"),
        ];
        for (spec, reason) in bad {
            assert_eq!(
                McuSpec::parse(spec).map_err(|e| e.reason),
                Err(reason),
                "{spec}"
            );
        }
        assert!(McuSpec::Sim.connector().is_none());
        let serial = McuSpec::parse("serial:/dev/ttyACM0")
            .expect("valid")
            .connector()
            .expect("hardware");
        assert_eq!(serial.device(), "/dev/ttyACM0");
    }

    #[tokio::test]
    async fn channel_pair_carries_bytes_and_reports_the_other_end_gone() {
        let (mut pi, mut mcu) = channel_pair("t");
        pi.send(b"\x01\x02\x00").await.expect("send");
        let mut buf = [0u8; 16];
        let n = mcu.recv(&mut buf).await.expect("recv");
        assert_eq!(&buf[..n], b"\x01\x02\x00");
        drop(pi);
        assert!(matches!(
            mcu.recv(&mut buf).await,
            Err(TransportError::Closed { .. })
        ));
    }

    #[tokio::test]
    async fn serial_open_of_a_missing_device_is_a_typed_error() {
        let connector = SerialConnector::new("/dev/seatrack-no-such-tty", DEFAULT_BAUD);
        match connector.connect().await {
            Err(TransportError::Open { device, .. }) => {
                assert_eq!(device, "/dev/seatrack-no-such-tty")
            }
            Err(other) => panic!("expected an open error, got {other}"),
            Ok(_) => panic!("a missing device opened"),
        }
    }

    #[tokio::test]
    async fn i2c_open_of_a_missing_bus_is_a_typed_error() {
        let connector = I2cConnector {
            bus: "/dev/i2c-seatrack-none".into(),
            address: 0x42,
            poll_interval: DEFAULT_I2C_POLL,
        };
        assert_eq!(connector.device(), "i2c:/dev/i2c-seatrack-none@0x42");
        assert!(matches!(
            connector.connect().await,
            Err(TransportError::Open { .. })
        ));
    }
}
