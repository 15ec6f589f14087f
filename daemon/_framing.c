/* daemon._framing: the read callback's MAVLink 2 framing of raw frames, compiled (issue 15).
 *
 * daemon.codec.MavlinkCodec.feed checks and splits a read into frames in Python, ~12 k
 * instructions a frame under callgrind: the 1 Hz bundle of status messages (seven frames) made
 * the daemon's costliest hover ticks. Scanner.scan does the same for the leading run of frames
 * that the Python loop would hand out as RawFrame — complete MAVLink 2 frames, no unknown
 * incompat flag, a raw message id, the CRC with its CRC_EXTRA right — and stops at the first
 * byte that is anything else (garbage, MAVLink 1, a decoded id, an incomplete or bad frame),
 * where the Python loop takes over in the state it would have reached itself: the same frames,
 * the same counters (tests/daemon/test_codec.py). Its RawFrame type is daemon.codec.RawFrame
 * wherever the module is built (the Python loop makes them too).
 * Signing is not done here: with a Signing the codec does not call it.
 *
 * Plain C99 on the CPython API with the buffer protocol; built by setup.py, optional=True
 * (without a compiler the Python loop does it all).
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <stddef.h>
#include <string.h>
#include <structmember.h>

#define STX_V2 0xFD
#define HEADER_V2 10
#define CRC_LEN 2
#define SIG_LEN 13
#define IFLAG_SIGNED 0x01
#define IDS (1 << 16) /* message ids the table covers: the common dialect's are below */

/* ---------------------------------------------------------------- RawFrame ------------ */

/* daemon.codec.RawFrame where this module is built: the same attributes and methods as the
 * Python class it replaces there (frame, msg_id, system, component; pymavlink's get_msgId,
 * get_srcSystem, get_srcComponent, get_msgbuf), made without an interpreted __init__. */
typedef struct {
    PyObject_HEAD
    PyObject *frame; /* bytes */
    long msg_id;
    int system, component;
} RawFrame;

static PyTypeObject RawFrameType;

static PyObject *raw_new(PyObject *frame, long msg_id, int system, int component) {
    RawFrame *self = PyObject_New(RawFrame, &RawFrameType);
    if (!self) return NULL;
    Py_INCREF(frame);
    self->frame = frame;
    self->msg_id = msg_id, self->system = system, self->component = component;
    return (PyObject *)self;
}

static PyObject *RawFrame_tp_new(PyTypeObject *type, PyObject *args, PyObject *kw) {
    static char *names[] = {"frame", "msg_id", "system", "component", NULL};
    PyObject *frame;
    long msg_id;
    int system, component;
    if (!PyArg_ParseTupleAndKeywords(args, kw, "Slii", names, &frame, &msg_id, &system,
                                     &component))
        return NULL;
    return raw_new(frame, msg_id, system, component);
}

static void RawFrame_dealloc(RawFrame *self) {
    Py_XDECREF(self->frame);
    PyObject_Free(self);
}

static PyObject *RawFrame_repr(RawFrame *self) {
    return PyUnicode_FromFormat("RawFrame(id %ld from %d/%d)", self->msg_id, self->system,
                                self->component);
}

static PyObject *RawFrame_get_msgId(RawFrame *self, PyObject *unused) {
    return PyLong_FromLong(self->msg_id);
}
static PyObject *RawFrame_get_srcSystem(RawFrame *self, PyObject *unused) {
    return PyLong_FromLong(self->system);
}
static PyObject *RawFrame_get_srcComponent(RawFrame *self, PyObject *unused) {
    return PyLong_FromLong(self->component);
}
static PyObject *RawFrame_get_msgbuf(RawFrame *self, PyObject *unused) {
    Py_INCREF(self->frame);
    return self->frame;
}

static PyMemberDef RawFrame_members[] = {
    {"frame", T_OBJECT_EX, offsetof(RawFrame, frame), READONLY, "the whole frame, bytes"},
    {"msg_id", T_LONG, offsetof(RawFrame, msg_id), READONLY, "its message id"},
    {"system", T_INT, offsetof(RawFrame, system), READONLY, "its source system"},
    {"component", T_INT, offsetof(RawFrame, component), READONLY, "its source component"},
    {NULL, 0, 0, 0, NULL}};

static PyMethodDef RawFrame_methods[] = {
    {"get_msgId", (PyCFunction)RawFrame_get_msgId, METH_NOARGS, "pymavlink's name"},
    {"get_srcSystem", (PyCFunction)RawFrame_get_srcSystem, METH_NOARGS, "pymavlink's name"},
    {"get_srcComponent", (PyCFunction)RawFrame_get_srcComponent, METH_NOARGS,
     "pymavlink's name"},
    {"get_msgbuf", (PyCFunction)RawFrame_get_msgbuf, METH_NOARGS, "pymavlink's name"},
    {NULL, NULL, 0, NULL}};

static PyTypeObject RawFrameType = {
    PyVarObject_HEAD_INIT(NULL, 0).tp_name = "daemon.codec.RawFrame",
    .tp_basicsize = sizeof(RawFrame),
    .tp_flags = Py_TPFLAGS_DEFAULT,
    .tp_doc = "A CRC-checked frame of one of the codec's raw_ids, not decoded",
    .tp_new = RawFrame_tp_new,
    .tp_dealloc = (destructor)RawFrame_dealloc,
    .tp_repr = (reprfunc)RawFrame_repr,
    .tp_members = RawFrame_members,
    .tp_methods = RawFrame_methods,
};

/* ---------------------------------------------------------------- the scanner ---------- */

typedef struct {
    PyObject_HEAD
    short extra[IDS]; /* CRC_EXTRA of each raw id; -1: not a raw id */
} Scanner;

/* MAVLink's crc_accumulate (CRC-16/MCRF4XX, as pymavlink's x25crc and fastcrc's). */
static inline unsigned short accumulate(unsigned char byte, unsigned short crc) {
    unsigned char tmp = (unsigned char)(byte ^ (crc & 0xFF));
    tmp = (unsigned char)(tmp ^ (tmp << 4));
    return (unsigned short)((crc >> 8) ^ ((unsigned short)tmp << 8) ^ ((unsigned short)tmp << 3) ^
                            (tmp >> 4));
}

static void Scanner_dealloc(Scanner *self) { Py_TYPE(self)->tp_free((PyObject *)self); }

/* Scanner(table): table holds 65536 int16, the CRC_EXTRA of each raw id, -1 else. */
static int Scanner_init(Scanner *self, PyObject *args, PyObject *kw) {
    PyObject *table;
    if (!PyArg_ParseTuple(args, "O", &table)) return -1;
    Py_buffer view;
    if (PyObject_GetBuffer(table, &view, PyBUF_C_CONTIGUOUS) < 0) return -1;
    if (view.len != (Py_ssize_t)sizeof(self->extra) || view.itemsize != (Py_ssize_t)sizeof(short)) {
        PyBuffer_Release(&view);
        PyErr_Format(PyExc_ValueError, "Scanner: the table must hold %d int16", IDS);
        return -1;
    }
    memcpy(self->extra, view.buf, sizeof(self->extra));
    PyBuffer_Release(&view);
    return 0;
}

/* The RawFrame of frame[:length]. */
static PyObject *raw_frame(const unsigned char *frame, Py_ssize_t length, long msg_id) {
    PyObject *bytes = PyBytes_FromStringAndSize((const char *)frame, length);
    if (!bytes) return NULL;
    PyObject *raw = raw_new(bytes, msg_id, frame[5], frame[6]);
    Py_DECREF(bytes);
    return raw;
}

/* scan(buf, start) -> (frames, stop): the RawFrames of the raw frames from buf[start] on, up
 * to stop, where the first byte that is not the start of one is (or the end of buf). */
static PyObject *Scanner_scan(Scanner *self, PyObject *const *args, Py_ssize_t nargs) {
    if (nargs != 2) return PyErr_Format(PyExc_TypeError, "scan: 2 arguments");
    Py_ssize_t i = PyLong_AsSsize_t(args[1]);
    if (i == -1 && PyErr_Occurred()) return NULL;
    Py_buffer view;
    if (PyObject_GetBuffer(args[0], &view, PyBUF_SIMPLE) < 0) return NULL;
    const unsigned char *b = (const unsigned char *)view.buf;
    const Py_ssize_t n = view.len;
    PyObject *out = PyList_New(0);
    if (!out || i < 0 || i > n) {
        if (out) PyErr_Format(PyExc_ValueError, "scan: start %zd outside [0, %zd]", i, n);
        Py_XDECREF(out);
        PyBuffer_Release(&view);
        return NULL;
    }
    while (n - i >= HEADER_V2 + CRC_LEN && b[i] == STX_V2) {
        const unsigned char *f = b + i;
        const int incompat = f[2];
        const Py_ssize_t length =
            HEADER_V2 + f[1] + CRC_LEN + ((incompat & IFLAG_SIGNED) ? SIG_LEN : 0);
        if (n - i < length || (incompat & ~IFLAG_SIGNED)) break;
        const long msg_id = (long)f[7] | (long)f[8] << 8 | (long)f[9] << 16;
        if (msg_id >= IDS || self->extra[msg_id] < 0) break;
        const Py_ssize_t end = HEADER_V2 + f[1]; /* the CRC's offset in the frame */
        unsigned short crc = 0xFFFF;
        for (Py_ssize_t k = 1; k < end; k++) crc = accumulate(f[k], crc);
        crc = accumulate((unsigned char)self->extra[msg_id], crc);
        if ((unsigned short)(f[end] | f[end + 1] << 8) != crc) break;
        PyObject *raw = raw_frame(f, length, msg_id);
        if (!raw || PyList_Append(out, raw) < 0) {
            Py_XDECREF(raw);
            Py_DECREF(out);
            PyBuffer_Release(&view);
            return NULL;
        }
        Py_DECREF(raw);
        i += length;
    }
    PyBuffer_Release(&view);
    return Py_BuildValue("(Nn)", out, i);
}

static PyMethodDef Scanner_methods[] = {
    {"scan", (PyCFunction)(void (*)(void))Scanner_scan, METH_FASTCALL,
     "the leading run of raw frames, checked, as RawFrames"},
    {NULL, NULL, 0, NULL}};

static PyTypeObject ScannerType = {
    PyVarObject_HEAD_INIT(NULL, 0).tp_name = "daemon._framing.Scanner",
    .tp_basicsize = sizeof(Scanner),
    .tp_flags = Py_TPFLAGS_DEFAULT,
    .tp_doc = "A codec's raw ids and their CRC_EXTRA (built by daemon.codec.MavlinkCodec)",
    .tp_new = PyType_GenericNew,
    .tp_init = (initproc)Scanner_init,
    .tp_dealloc = (destructor)Scanner_dealloc,
    .tp_methods = Scanner_methods,
};

static struct PyModuleDef module = {PyModuleDef_HEAD_INIT, "daemon._framing",
                                    "MAVLink 2 framing of raw frames, compiled", -1, NULL};

PyMODINIT_FUNC PyInit__framing(void) {
    if (PyType_Ready(&ScannerType) < 0 || PyType_Ready(&RawFrameType) < 0) return NULL;
    PyObject *m = PyModule_Create(&module);
    if (!m) return NULL;
    Py_INCREF(&RawFrameType);
    if (PyModule_AddObject(m, "RawFrame", (PyObject *)&RawFrameType) < 0) {
        Py_DECREF(&RawFrameType);
        Py_DECREF(m);
        return NULL;
    }
    Py_INCREF(&ScannerType);
    if (PyModule_AddObject(m, "Scanner", (PyObject *)&ScannerType) < 0) {
        Py_DECREF(&ScannerType);
        Py_DECREF(m);
        return NULL;
    }
    return m;
}
