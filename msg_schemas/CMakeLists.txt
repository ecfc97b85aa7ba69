# dfc_msgs: the wire format of dfc_ros. Built with the ROS 2 Jazzy PyPI wheels (no /opt/ros):
#   cmake -S msg_schemas -B build/msg -DCMAKE_INSTALL_PREFIX=<venv> -DPython3_EXECUTABLE=<venv>/bin/python
#   with AMENT_PREFIX_PATH=<venv> and CMAKE_PREFIX_PATH=<venv> (launch_scripts/setup.sh does this).
cmake_minimum_required(VERSION 3.16)
project(dfc_msgs)

find_package(ament_cmake REQUIRED)
find_package(rosidl_default_generators REQUIRED)
find_package(std_msgs REQUIRED)
find_package(builtin_interfaces REQUIRED)

rosidl_generate_interfaces(${PROJECT_NAME}
  "msg/Features.msg"
  "msg/Action.msg"
  "msg/SimState.msg"
  DEPENDENCIES std_msgs builtin_interfaces
)

ament_export_dependencies(rosidl_default_runtime)
ament_package()

# The wheels' exported <pkg>__rosidl_generator_py targets carry the include dirs of the
# machine the wheels were built on (/opt/python/cp311-cp311/...), which do not exist here and
# make CMake's generate step fail. Our build finds Python's and numpy's headers itself, so
# clear those stale paths on every such imported target (they are all known by now: the
# generate step runs after this file).
get_property(_dfc_imported DIRECTORY PROPERTY IMPORTED_TARGETS)
foreach(_tgt IN LISTS _dfc_imported)
  if(_tgt MATCHES "__rosidl_generator_py$")
    set_property(TARGET ${_tgt} PROPERTY INTERFACE_INCLUDE_DIRECTORIES "")
  endif()
endforeach()
