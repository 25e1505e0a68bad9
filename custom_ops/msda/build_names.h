// The custom op's domain and name, given by the build (custom_ops/build.py from
// custom_ops/msda/constants.py) so that the C++ registrations and the Python side
// cannot disagree. Included by each engine's registration (register.cc, openvino_ext.cc).
#pragma once

#ifndef SOFI_EDGE_DOMAIN
#error "SOFI_EDGE_DOMAIN must be defined by the build (custom_ops.msda.constants.DOMAIN)"
#endif
#ifndef SOFI_EDGE_MSDA_OP
#error "SOFI_EDGE_MSDA_OP must be defined by the build (custom_ops.msda.constants.OP)"
#endif
